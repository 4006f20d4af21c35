// Matrix products through shaders/gemm/gemm.comp: linear layers (also over the channels
// of NCHW tensors), batched matmul. Fused epilogue: bias, residual, scale.
#include <algorithm>
#include <optional>
#include <vector>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

struct Tiles {
  uint32_t wg_x, wg_y, tm, tn;
};

constexpr int64_t kCpuKSlice = 768;

// The specialization constants of shaders/gemm/gemm_vec4.comp, by constant_id.
struct GemmVec4Constants {
  uint32_t wg_x = 8, wg_y = 8;  // 0, 1: the workgroup
  uint32_t unused2 = 8, unused3 = 8;
  uint32_t bias = 0;            // 4: 0 none, 1 per column, 2 per row
  uint32_t residual = 0;        // 5: add binding 3 (the residual, or earlier K slices' sums)
  uint32_t nt = 0;              // 6: B transposed
  uint32_t tm = 8;              // 7: rows of C an invocation (8, 16, 32)
  uint32_t r4 = 0;              // 8: binding 3 as vec4 texels
  uint32_t geglu = 0;           // 9: GEGLU epilogue
  uint32_t row_loop = 0;        // 10: ROW_LOOP (common.glsl)
  uint32_t nc4 = 2;             // 11: columns of C an invocation, in fours
  std::vector<uint32_t> words() const {
    return {wg_x, wg_y, unused2, unused3, bias, residual, nt, tm, r4, geglu, row_loop, nc4};
  }
};

// C's columns and K from which fp32 operands take the vec4 kernel's large blocks, 32 rows
// x 16 columns an invocation instead of 16 x 8: 2.5x the FMAs per texel fetch, but
// pipelines that compile several times slower, which only wide layers win back
// (SD-2.1's channels are 320 and more; the shipped model's are 256 or less). fp16
// operands read 8 values a fetch and gained nothing from them (docs/lavapipe-kernels.md).
constexpr int64_t kCpuLargeBlockWidth = 320;

Tiles gemm_tiles(const Dispatcher& d) {
  // CPU devices: 8x8 register blocks (docs/lavapipe-kernels.md); GPUs: smaller blocks, more threads.
  return d.cpu_device() ? Tiles{8, 8, 8, 8} : Tiles{16, 16, 4, 4};
}

// Elements spanned by rows [r0, r0 + rows) of a strided operand within one batch.
uint64_t extent(const Strides& s, int64_t rows, int64_t cols) {
  return static_cast<uint64_t>((rows - 1) * s.r + (cols - 1) * s.c + 1);
}

// The vec4 kernel reads A along K and B along N (NN) or along K (B transposed: NT),
// both in whole texels of `per_texel` elements (4: vec4 views; 8: packed fp16).
enum class Vec4Layout { none, nn, nt };

Vec4Layout vec4_layout(const GemmSpec& s, int64_t per_texel) {
  auto whole = [per_texel](int64_t v) { return v % per_texel == 0; };
  const bool a_ok = s.a.c == 1 && whole(s.K) && (whole(s.a.r) || s.M == 1) && whole(s.a.b) && whole(s.a_base);
  if (!a_ok || !whole(s.bm.b) || !whole(s.b_base)) return Vec4Layout::none;
  if (s.bm.c == 1 && whole(s.N) && whole(s.bm.r)) return Vec4Layout::nn;
  if (s.bm.r == 1 && (whole(s.bm.c) || s.N == 1)) return Vec4Layout::nt;
  return Vec4Layout::none;
}

}  // namespace

namespace detail {

CoopmatConstants coopmat_constants(const Dispatcher& d, int64_t M, int64_t N, bool geglu) {
  const vk::MatrixShape& shape = d.matrix_shape();
  CoopmatConstants c;
  c.mm = shape.m, c.mn = shape.n, c.mk = shape.k;
  // a slot of about 32 x 32 (2 x 2 fragments of 16 x 16), K staged 32 deep
  c.tm = std::max<uint32_t>(1, 32 / c.mm);
  c.tn = std::max<uint32_t>(geglu ? 2 : 1, 32 / c.mn);
  c.ksteps = std::max<uint32_t>(1, 32 / c.mk);
  // 2 x 2 slots, fewer where C has fewer rows or columns than one slot covers
  c.sg_m = M > int64_t{c.tm} * c.mm ? 2 : 1;
  c.sg_n = N > int64_t{c.tn} * c.mn / (geglu ? 2 : 1) ? 2 : 1;
  c.geglu = geglu ? 1 : 0;
  // (never less than one of the device's subgroups: a partial one cannot hold a fragment)
  c.invocations = std::max(c.sg_m * c.sg_n * d.coopmat_subgroup_size(), d.limits().max_subgroup_size);
  const uint64_t shared = 2ull * c.tile_m() * (c.ksteps * c.mk + 8) + 2ull * c.ksteps * c.mk * (c.sg_n * c.tn * c.mn + 8) +
                          4ull * c.sg_m * c.sg_n * c.tm * c.mm * c.tn * c.mn;
  check(shared <= d.limits().max_shared_memory, "cooperative-matrix GEMM: its tile needs ", shared,
        " bytes of shared memory and the device has ", d.limits().max_shared_memory);
  return c;
}

void record_gemm(Dispatcher& d, const std::string& label, const GemmSpec& s, const TensorRef& A, const TensorRef& B,
                 const TensorRef* bias_ref, const TensorRef* res_ref, const TensorRef& out) {
  const TensorRef& bias = bias_ref ? *bias_ref : A;
  const TensorRef& res = res_ref ? *res_ref : A;
  Tiles t = gemm_tiles(d);
  check(!s.geglu || (!s.residual && s.alpha == 1.0f && s.div == 1.0f), label,
        ": a GEGLU epilogue takes no residual or scale (internal error)");
  const int64_t b_cols = s.geglu ? 2 * s.N : s.N;  // columns of B

  // Work in chunks of (batches, rows of M) whose bindings fit the device. Rows can
  // be split only when A's and C's rows are their outer axis.
  const uint64_t limit = d.max_binding_elements() - 64;
  auto batch_extent = [&](const Strides& st, int64_t rows, int64_t cols, int64_t nb) {
    return static_cast<uint64_t>((nb - 1) * st.b) + extent(st, rows, cols);
  };
  const uint64_t b_one = extent(s.bm, s.K, b_cols);  // one batch of B, which is never split
  check(b_one <= limit, label, ": its ", s.K, " x ", b_cols, " operand (", b_one,
        " elements) exceeds the device's binding limit (", limit, " elements)");
  int64_t batch_chunk = s.batch, row_chunk = s.M;
  auto fits = [&](int64_t nb, int64_t rows) {
    return batch_extent(s.a, rows, s.K, nb) <= limit && batch_extent(s.c, rows, s.N, nb) <= limit &&
           (s.bm.b == 0 ? extent(s.bm, s.K, b_cols) : batch_extent(s.bm, s.K, b_cols, nb)) <= limit;
  };
  while (batch_chunk > 1 && !fits(batch_chunk, s.M)) batch_chunk = (batch_chunk + 1) / 2;
  if (!fits(batch_chunk, s.M)) {
    check(s.a.r >= s.a.c * s.K && s.c.r >= s.c.c * s.N, label, ": operands of ", s.M, "x", s.K, " by ", s.K, "x",
          s.N, " exceed the device's binding limit and cannot be split");
    while (row_chunk > 1 && !fits(1, row_chunk)) row_chunk = (row_chunk + 1) / 2;
    check(fits(1, row_chunk), label, ": one row exceeds the device's binding limit");
  }
  // fp16 operands are read packed, 8 halves a fetch, where the layout allows:
  // twice the FMAs per fetch of the vec4 kernel.
  const bool f16_operands = A.dtype == DType::f16 && B.dtype == DType::f16;
  Vec4Layout layout8 = d.cpu_device() && f16_operands ? vec4_layout(s, 8) : Vec4Layout::none;
  if (s.geglu && layout8 == Vec4Layout::nn) layout8 = Vec4Layout::none;  // its 8-column texels hold h only
  const Vec4Layout layout4 = d.cpu_device() ? vec4_layout(s, 4) : Vec4Layout::none;

  for (int64_t b0 = 0; b0 < s.batch; b0 += batch_chunk) {
    int64_t nb = std::min(batch_chunk, s.batch - b0);
    for (int64_t m0 = 0; m0 < s.M; m0 += row_chunk) {
      int64_t rows = std::min(row_chunk, s.M - m0);
      const uint64_t a_first = s.a_base + b0 * s.a.b + m0 * s.a.r, a_count = batch_extent(s.a, rows, s.K, nb);
      const uint64_t b_first = s.b_base + (s.bm.b == 0 ? 0 : b0 * s.bm.b);
      const uint64_t b_count = s.bm.b == 0 ? extent(s.bm, s.K, b_cols) : batch_extent(s.bm, s.K, b_cols, nb);
      const uint64_t c_first = s.c_base + b0 * s.c.b + m0 * s.c.r, c_count = batch_extent(s.c, rows, s.N, nb);
      Window wa = d.window(A, a_first, a_count);
      Window wb = d.window(B, b_first, b_count);
      std::optional<Window> wa4, wb4;
      Vec4Layout layout = layout8;
      if (layout8 != Vec4Layout::none) {
        wa4 = d.window_packed8(A, a_first, a_count);
        wb4 = d.window_packed8(B, b_first, b_count);
      }
      const bool packed = wa4 && wb4;
      if (!packed && layout4 != Vec4Layout::none) {
        layout = layout4;
        wa4 = d.window_vec4(A, a_first, a_count);
        wb4 = d.window_vec4(B, b_first, b_count);
      }
      Window wc = d.window(out, c_first, c_count);
      Window wbias = s.bias == 2 ? d.window(bias, m0, rows) : s.bias == 1 ? d.whole(bias) : d.window(bias, 0, 1);
      Window wr = s.residual ? d.window(res, c_first, c_count) : d.window(res, 0, 1);
      GemmPush push{i32(rows), i32(s.N), i32(s.K), i32(wa.shift), i32(s.a.b), i32(s.a.r), i32(s.a.c),
             i32(wb.shift), i32(s.bm.b), i32(s.bm.r), i32(s.bm.c), i32(wc.shift), i32(s.c.b), i32(s.c.r),
             i32(s.c.c), i32(wbias.shift), i32(wr.shift), s.alpha, s.div};
      const uint32_t bias_kind = static_cast<uint32_t>(s.bias), residual = s.residual ? 1u : 0u;
      const uint32_t geglu = s.geglu ? 1u : 0u;
      if (d.coopmat()) {  // matrix units
        CoopmatConstants c = coopmat_constants(d, rows, s.N, s.geglu);
        c.bias = bias_kind, c.residual = residual;
        std::array<uint32_t, 3> groups{ceil_div(s.N, c.tile_n()), ceil_div(rows, c.tile_m()), static_cast<uint32_t>(nb)};
        d.dispatch("gemm_coopmat", c.words(), {wa, wb, wbias, wr}, wc, push, groups, label);
        continue;
      }
      if (!d.cpu_device()) {  // GPUs: shared-memory tiles
        std::array<uint32_t, 3> groups{ceil_div(s.N, s.geglu ? 32 : 64), ceil_div(rows, 64), static_cast<uint32_t>(nb)};
        d.dispatch("gemm_tiled", {bias_kind, residual, geglu}, {wa, wb, wbias, wr}, wc, push, groups, label);
        continue;
      }
      if (wa4 && wb4) {
        // 16 rows of C an invocation where M has them (faster than 8 at SD-2.1's
        // shapes); wide fp32 products take 32 rows and 16 columns (kCpuLargeBlockWidth)
        const bool large = !packed && std::min(s.N, s.K) >= kCpuLargeBlockWidth;
        const uint32_t tm = large && rows >= 32 ? 32 : rows >= 16 ? 16 : 8;
        const uint32_t nc4 = large ? 4 : 2;  // columns of C an invocation computes, in fours
        const int64_t cols = s.geglu ? 2 * nc4 : 4 * nc4;  // columns of C an invocation writes
        std::array<uint32_t, 3> groups{ceil_div(s.N, 8 * cols), ceil_div(rows, 8 * tm), static_cast<uint32_t>(nb)};
        const uint32_t nt = layout == Vec4Layout::nt ? 1u : 0u;
        // K in slices of kCpuKSlice, each dispatch adding to C, so the operand strips
        // stay in cache; two full slices at least (K = 1280 ran as fast whole). fp32
        // outputs only: an fp16 C would round every partial sum. Not with GEGLU: its
        // epilogue needs the whole sums.
        const int64_t kc = out.dtype == DType::f32 && s.K >= 2 * kCpuKSlice && !s.geglu ? kCpuKSlice : s.K;
        // C as vec4 texels where its rows are whole texels: two stores a row instead of eight
        std::optional<Window> wc4;
        if (s.c.c == 1 && s.N % 4 == 0 && s.c.r % 4 == 0 && s.c.b % 4 == 0) wc4 = d.window_vec4(out, c_first, c_count);
        if (wc4) push.c_off = i32(wc4->shift);
        // with C as vec4 texels, the residual (or the partial sums of earlier K slices)
        // is read the same way: one fetch where four scalar ones were
        const std::optional<Window> wr4 = wc4 && s.residual ? d.window_vec4(res, c_first, c_count) : std::nullopt;
        for (int64_t k0 = 0; k0 < s.K; k0 += kc) {
          const bool first = k0 == 0, last = k0 + kc >= s.K;
          const std::optional<Window>& r4 = first ? wr4 : wc4;  // what binding 3 reads, as vec4 texels
          const bool vec4_r = (!first || s.residual) && r4.has_value();
          auto p = push;
          p.K = i32(std::min(kc, s.K - k0));
          p.a_off = i32(wa4->shift + k0);
          p.b_off = i32(wb4->shift + k0 * (nt ? 1 : s.bm.r));
          p.div = last ? s.div : 1.0f;
          if (!first) p.r_off = i32(wc.shift);
          if (vec4_r) p.r_off = i32(r4->shift);
          const char* shader = packed ? (wc4 ? "gemm_h8_o4" : "gemm_h8") : (wc4 ? "gemm_vec4_o4" : "gemm_vec4");
          GemmVec4Constants c;
          c.bias = first ? bias_kind : 0u;
          c.residual = first ? residual : 1u;  // later slices add to the partial sums in C
          c.nt = nt;
          c.tm = tm;
          c.r4 = vec4_r ? 1u : 0u;
          c.geglu = geglu;
          c.row_loop = d.row_loop();
          c.nc4 = nc4;
          d.dispatch(shader, c.words(), {*wa4, *wb4, wbias, vec4_r ? *r4 : first ? wr : wc}, wc4 ? *wc4 : wc, p, groups, label);
        }
        continue;
      }
      std::array<uint32_t, 3> groups{ceil_div(s.N, t.wg_x * (s.geglu ? t.tn / 2 : t.tn)),
                                     ceil_div(rows, t.wg_y * t.tm), static_cast<uint32_t>(nb)};
      d.dispatch("gemm", {t.wg_x, t.wg_y, t.tm, t.tn, bias_kind, residual, geglu}, {wa, wb, wbias, wr}, wc, push,
                 groups, label);
    }
  }
}

}  // namespace detail

namespace {

class GemmNode : public Op {
 public:
  GemmNode(std::string name, GemmSpec s) : name_(std::move(name)), s_(s) {}
  std::string name() const override { return name_; }
  double flops(std::span<const TensorRef>, const TensorRef&) const override {
    return 2.0 * static_cast<double>(s_.batch * s_.M * s_.N * s_.K) * (s_.geglu ? 2.0 : 1.0);
  }

  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    record_gemm(d, name_, s_, in[0], in[1], s_.bias ? &in[2] : nullptr, s_.residual ? &in[s_.bias ? 3 : 2] : nullptr,
                out);
  }

 private:
  std::string name_;
  GemmSpec s_;
};

Value make_gemm(const char* name, const GemmSpec& s, Value a, Value b, Value bias, Value residual, const Shape& out) {
  Graph& g = graph_of(name, {a, b, bias, residual});
  std::vector<Value> inputs{a, b};
  if (bias) inputs.push_back(bias);
  if (residual) {
    check(residual.shape() == out, name, ": residual ", residual.shape(), " does not match the output ", out);
    inputs.push_back(residual);
  }
  return add_node<GemmNode>(g, inputs, out, name, s);
}

void check_weight(const char* name, Value w, Value bias, int64_t K) {
  check(w.rank() == 2, name, ": weight must be [N, K], got ", w.shape());
  check(w.dim(1) == K, name, ": input has ", K, " features but weight is ", w.shape());
  if (bias) check(bias.rank() == 1 && bias.dim(0) == w.dim(0), name, ": bias ", bias.shape(), " for weight ", w.shape());
}

}  // namespace

namespace detail {

// A 1x1, stride-1, unpadded convolution is a GEMM per sample: W [Co, Ci] x X [Ci, HW].
Value conv1x1_as_gemm(Value x, Value weight, Value bias, Value residual, float output_scale) {
  const int64_t B = x.dim(0), Ci = x.dim(1), HW = x.dim(2) * x.dim(3), Co = weight.dim(0);
  GemmSpec s;
  s.batch = B, s.M = Co, s.N = HW, s.K = Ci;
  s.a = {0, Ci, 1};
  s.bm = {Ci * HW, HW, 1};
  s.c = {Co * HW, HW, 1};
  s.bias = bias ? 2 : 0;
  s.residual = static_cast<bool>(residual);
  s.div = output_scale;
  Value w2 = weight.graph()->reshape(weight, {Co, Ci});
  return make_gemm("conv2d_1x1", s, w2, x, bias, residual, {B, Co, x.dim(2), x.dim(3)});
}
}  // namespace detail

namespace {

// x [..., K] by W [N, K] (or [2N, K] with GEGLU) -> [..., N], after its checks.
Value linear_gemm(const char* name, Value x, Value weight, Value bias, Value residual, bool geglu) {
  check(x.rank() >= 1, name, ": input has no dimensions");
  const int64_t K = x.dim(-1);
  check_weight(name, weight, bias, K);
  check(!geglu || weight.dim(0) % 2 == 0, name, ": weight ", weight.shape(), " has an odd number of rows");
  const int64_t N = geglu ? weight.dim(0) / 2 : weight.dim(0), M = numel(x.shape()) / K;
  GemmSpec s;
  s.M = M, s.N = N, s.K = K;
  s.a = {0, K, 1};
  // W[n][k] read as (k, n): B transposed, which the vec4 kernel reads along K. On
  // lavapipe that beat W^T [K, N] read along N by 1.2-1.4x at N >= 2560 (each
  // workgroup's strip of W is then contiguous).
  s.bm = {0, 1, K};
  s.c = {0, N, 1};
  s.bias = bias ? 1 : 0;
  s.residual = static_cast<bool>(residual);
  s.geglu = geglu;
  Shape out = x.shape();
  out.back() = N;
  return make_gemm(name, s, x, weight, bias, residual, out);
}

}  // namespace

Value linear(Value x, Value weight, Value bias, Value residual) {
  return linear_gemm("linear", x, weight, bias, residual, false);
}

Value linear_geglu(Value x, Value weight, Value bias) { return linear_gemm("linear_geglu", x, weight, bias, {}, true); }

Value linear_from_channels(Value x, Value weight, Value bias) {
  check(x.rank() == 4, "linear_from_channels: input must be [B, C, H, W], got ", x.shape());
  const int64_t B = x.dim(0), K = x.dim(1), HW = x.dim(2) * x.dim(3);
  check_weight("linear_from_channels", weight, bias, K);
  const int64_t N = weight.dim(0);
  // Computed transposed, C^T = W X per sample, so both operands are read along
  // their contiguous axes: A = W [N, K], B = X [K, HW]; C^T(n, m) lands at tokens[m][n].
  GemmSpec s;
  s.batch = B, s.M = N, s.N = HW, s.K = K;
  s.a = {0, K, 1};
  s.bm = {K * HW, HW, 1};
  s.c = {HW * N, 1, N};
  s.bias = bias ? 2 : 0;
  return make_gemm("linear_from_channels", s, weight, x, bias, {}, {B, HW, N});
}

Value linear_to_channels(Value x, Value weight, Value bias, Value residual, int64_t height, int64_t width) {
  check(x.rank() == 3 && x.dim(1) == height * width, "linear_to_channels: input ", x.shape(), " is not [B, ",
        height, "*", width, ", K]");
  const int64_t B = x.dim(0), HW = x.dim(1), K = x.dim(2);
  check_weight("linear_to_channels", weight, bias, K);
  const int64_t N = weight.dim(0);
  GemmSpec s;
  s.batch = B, s.M = HW, s.N = N, s.K = K;
  s.a = {HW * K, K, 1};
  s.bm = {0, 1, K};  // W read along K, as in linear()
  s.c = {N * HW, 1, HW};  // token m, channel n of NCHW
  s.bias = bias ? 1 : 0;
  s.residual = static_cast<bool>(residual);
  return make_gemm("linear_to_channels", s, x, weight, bias, residual, {B, N, height, width});
}

Value matmul(Value a, Value b, float alpha) {
  check(a.rank() == 3 && b.rank() == 3 && a.dim(0) == b.dim(0) && a.dim(2) == b.dim(1),
        "matmul: shapes ", a.shape(), " and ", b.shape(), " are not [B, M, K] and [B, K, N]");
  const int64_t B = a.dim(0), M = a.dim(1), K = a.dim(2), N = b.dim(2);
  GemmSpec s;
  s.batch = B, s.M = M, s.N = N, s.K = K;
  s.a = {M * K, K, 1};
  s.bm = {K * N, N, 1};
  s.c = {M * N, N, 1};
  s.alpha = alpha;
  return make_gemm("matmul", s, a, b, {}, {}, {B, M, N});
}

namespace ref {

HostTensor linear(const HostTensor& x, const HostTensor& w, const HostTensor* bias, const HostTensor* residual) {
  const int64_t K = x.shape.back(), N = w.shape[0], M = x.numel() / K;
  Shape s = x.shape;
  s.back() = N;
  HostTensor y(s);
  for (int64_t m = 0; m < M; ++m)
    for (int64_t n = 0; n < N; ++n) {
      double acc = 0;
      for (int64_t k = 0; k < K; ++k) acc += double(x.data[m * K + k]) * w.data[n * K + k];
      if (bias) acc += bias->data[n];
      if (residual) acc += residual->data[m * N + n];
      y.data[m * N + n] = static_cast<float>(acc);
    }
  return y;
}

HostTensor matmul(const HostTensor& a, const HostTensor& b, float alpha) {
  const int64_t B = a.shape[0], M = a.shape[1], K = a.shape[2], N = b.shape[2];
  HostTensor y({B, M, N});
  for (int64_t bi = 0; bi < B; ++bi)
    for (int64_t m = 0; m < M; ++m)
      for (int64_t n = 0; n < N; ++n) {
        double acc = 0;
        for (int64_t k = 0; k < K; ++k) acc += double(a.data[(bi * M + m) * K + k]) * b.data[(bi * K + k) * N + n];
        y.data[(bi * M + m) * N + n] = static_cast<float>(acc * alpha);
      }
  return y;
}

HostTensor channels_to_tokens(const HostTensor& x) {
  const int64_t B = x.shape[0], C = x.shape[1], HW = x.shape[2] * x.shape[3];
  HostTensor y({B, HW, C});
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t p = 0; p < HW; ++p) y.data[(b * HW + p) * C + c] = x.data[(b * C + c) * HW + p];
  return y;
}

HostTensor tokens_to_channels(const HostTensor& x, int64_t h, int64_t w) {
  const int64_t B = x.shape[0], HW = x.shape[1], C = x.shape[2];
  HostTensor y({B, C, h, w});
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t p = 0; p < HW; ++p) y.data[(b * C + c) * HW + p] = x.data[(b * HW + p) * C + c];
  return y;
}

}  // namespace ref
}  // namespace diffcalib::ops
