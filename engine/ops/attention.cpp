// Multi-head attention. Three paths:
// - on graphs for CPU devices, head dimensions of whole texels up to 64: fused, lanes
//   over queries (shaders/attention/attention_rows.comp), no scores written; on lavapipe
//   faster than the GEMMs at SD-2.1's 32x32 and 16x16 levels (KernelOptions::attention_rows);
// - through GEMMs (self attention and other long key ranges): per chunk of queries,
//   the scores S = scale Q K^T [B, heads, Nq, Nk] in fp32 (the vec4 GEMM with B
//   transposed on CPU devices), a row softmax in place (shaders/attention/softmax_rows.comp),
//   then P V. Chunks of (samples, queries) keep each score block under
//   kScoreElementsPerChunk, so 96x96-latent attention in a batch of 10 fits.
// - fused (shaders/attention/attention.comp) for the rest (cross attention on a few tokens,
//   odd sizes): QK^T, online softmax and the product with V in one kernel. On matrix
//   units (graphs for the cooperative-matrix family, head dimensions up to
//   kCoopmatMaxHeadDim) every attention takes this path, as
//   shaders/attention/attention_coopmat.comp: both products on the units.
#include <algorithm>
#include <cmath>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

// The most score elements one (samples, queries) chunk of GEMM attention holds (64 MiB).
constexpr int64_t kScoreElementsPerChunk = int64_t{1} << 24;

// Head dimensions the cooperative-matrix attention takes: its tiles of Q, K, V and
// the output stay in 32 KiB of shared memory (the least Vulkan allows) with the
// 16x16 units; larger ones (the VAE's one head of 512) run through the GEMMs.
constexpr int64_t kCoopmatMaxHeadDim = 128;
// Keys a link of it takes where the driver limits loop iterations (lavapipe,
// KernelOptions::loop_limit): a 16-key step costs an invocation at most about 300
// iterations at D = 128, so 64 steps stay well under 65535.
constexpr int64_t kCoopmatLimitedKeys = 1024;

// attention_coopmat.comp's specialization constants for head dimension D, or nullopt
// where its tiles exceed the device's shared memory.
std::optional<std::vector<uint32_t>> coopmat_attention_constants(const Dispatcher& d, int64_t D, uint32_t* queries) {
  const vk::MatrixShape& u = d.matrix_shape();
  const uint32_t side = std::max(u.n, u.k);
  const uint32_t dp = static_cast<uint32_t>((D + side - 1) / side * side);
  auto shared = [&](uint32_t bq, uint32_t bk) {
    return 2ull * (bq * (dp + 8) + 2ull * bk * (dp + 8) + bq * (bk + 8)) + 4ull * (bq * std::max(bk, dp) + bq * dp + 3 * bq);
  };
  for (const auto [bq, bk] : {std::pair{2 * u.m, 2 * side}, std::pair{u.m, 2 * side}, std::pair{u.m, side}}) {
    if (shared(bq, bk) > d.limits().max_shared_memory) continue;
    *queries = bq;
    const uint32_t invocations = std::max(4 * d.coopmat_subgroup_size(), d.limits().max_subgroup_size);
    return std::vector<uint32_t>{invocations, u.m, u.n, u.k, bq, bk, dp, static_cast<uint32_t>(D)};
  }
  return std::nullopt;
}

// One dispatch chain link: keys [k_begin, k_end) of every (query, head) row. The
// inputs are q, k, v and the running state (ignored by the first link); the output
// is the next state [B, Nq, heads, D + 2] (fp32), or the attention output for the
// last link.
class AttentionNode : public Op {
 public:
  AttentionNode(int heads, float scale, int64_t k_begin, int64_t k_end, bool first, bool last)
      : heads_(heads), scale_(scale), k_begin_(k_begin), k_end_(k_end), first_(first), last_(last) {}
  std::string name() const override { return "attention"; }
  double flops(std::span<const TensorRef> in, const TensorRef&) const override {
    // two products of Nq x (keys of this link) x (H*D) per sample
    return 4.0 * static_cast<double>(in[0].numel()) * static_cast<double>(k_end_ - k_begin_);
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &q = in[0], &k = in[1], &v = in[2], &state = in[3];
    const int64_t B = q.shape[0], Nq = q.shape[1], Nk = k.shape[1], HD = q.shape[2], D = HD / heads_;
    const uint64_t q_per = static_cast<uint64_t>(Nq * HD), k_per = static_cast<uint64_t>(Nk * HD);
    const bool shared_kv = k.shape[0] == 1;  // one k and v for every sample
    const uint64_t s_per = static_cast<uint64_t>(Nq * heads_ * (D + 2));
    const uint64_t o_per = last_ ? q_per : s_per;
    const bool uses_state = !first_ || !last_;  // reads or writes the running state
    uint64_t per = d.slices_per_binding(std::max({q_per, k_per, uses_state ? s_per : 0}), name());
    for_chunks(static_cast<uint64_t>(B), per, [&](uint64_t first, uint64_t n) {
      const uint64_t kv_first = shared_kv ? 0 : first * k_per, kv_count = shared_kv ? k_per : n * k_per;
      Window wq = d.window(q, first * q_per, n * q_per), wk = d.window(k, kv_first, kv_count);
      Window wv = d.window(v, kv_first, kv_count), wo = d.window(out, first * o_per, n * o_per);
      // the first link has no state: it binds q in its place and never reads it
      Window ws = first_ ? wq : d.window(state, first * s_per, n * s_per);
      struct {
        int32_t Nq, Nk, H;
        int32_t q_off, q_sb, q_sn, k_off, k_sb, k_sn, v_off, v_sb, v_sn, o_off, o_sb, o_sn;
        float scale;
        int32_t k_begin, k_end, first, last, s_off;
      } push{i32(Nq), i32(Nk), heads_, i32(wq.shift), i32(q_per), i32(HD), i32(wk.shift), i32(shared_kv ? 0 : k_per),
             i32(HD), i32(wv.shift), i32(shared_kv ? 0 : k_per), i32(HD), i32(wo.shift), i32(q_per), i32(HD), scale_,
             i32(k_begin_), i32(k_end_), first_ ? 1 : 0, last_ ? 1 : 0, i32(ws.shift)};
      uint32_t queries = 0;
      if (const auto c = d.coopmat() ? coopmat_attention_constants(d, D, &queries) : std::nullopt) {
        d.dispatch("attention_coopmat", *c, {wq, wk, wv, ws}, wo, push,
                   {ceil_div(Nq, queries), static_cast<uint32_t>(heads_), static_cast<uint32_t>(n)}, name());
        return;
      }
      // keys per online-softmax block: 16, or all of them when fewer (cross attention on 2 tokens)
      const uint32_t kb = static_cast<uint32_t>(std::min<int64_t>(16, k_end_ - k_begin_));
      d.dispatch("attention", {static_cast<uint32_t>(D), kb}, {wq, wk, wv, ws}, wo, push,
                 {ceil_div(Nq, 64), static_cast<uint32_t>(heads_), static_cast<uint32_t>(n)}, name());
    });
  }

 private:
  int heads_;
  float scale_;
  int64_t k_begin_, k_end_;
  bool first_, last_;
};

// Fused attention for CPU devices (shaders/attention/attention_rows.comp): lanes over queries,
// rows_queries() of them an invocation, keys in blocks of kRowsKeyBlock with an online
// softmax. Each key and value fetch serves every query of the invocation, and on
// lavapipe fetches cost more than the multiply-adds, so long attentions take 16
// queries, short ones 4 or 8; 16 only from 1,024 keys, since its unrolled body is
// slow to compile (docs/lavapipe-kernels.md). The count changes no arithmetic: each
// query's sums run in the same order.
constexpr int64_t kRowsKeyBlock = 4;

// `pinned` (KernelOptions::attention_queries) where it is a tier, else by length.
int64_t rows_queries(int64_t Nq, int64_t Nk, int pinned) {
  if (pinned == 4 || pinned == 8 || pinned == 16) return pinned;
  if (Nq >= 256 && Nk >= 1024) return 16;
  return (Nq >= 256 && Nk >= 256) || Nq >= 1024 ? 8 : 4;
}

class AttentionRowsNode : public Op {
 public:
  AttentionRowsNode(int heads, float scale, int pinned_queries)
      : heads_(heads), scale_(scale), pinned_queries_(pinned_queries) {}
  std::string name() const override { return "attention_rows"; }
  double flops(std::span<const TensorRef> in, const TensorRef&) const override {
    // Q K^T and P V: 2 * Nq * Nk * (H * D) multiply-adds per sample
    return 4.0 * static_cast<double>(in[0].numel()) * static_cast<double>(in[1].shape[1]);
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &q = in[0], &k = in[1], &v = in[2];
    const int64_t B = q.shape[0], Nq = q.shape[1], Nk = k.shape[1], HD = q.shape[2], D = HD / heads_;
    const uint64_t q_per = static_cast<uint64_t>(Nq * HD), k_per = static_cast<uint64_t>(Nk * HD);
    const bool shared_kv = k.shape[0] == 1;  // one k and v for every sample
    for_chunks(static_cast<uint64_t>(B), d.slices_per_binding(std::max(q_per, k_per), name()),
               [&](uint64_t first, uint64_t n) {
      const uint64_t kv_first = shared_kv ? 0 : first * k_per, kv_count = shared_kv ? k_per : n * k_per;
      std::optional<Window> wq = d.window_vec4(q, first * q_per, n * q_per), wo = d.window_vec4(out, first * q_per, n * q_per);
      // fp16 k and v 8 halves a fetch where their rows and heads are whole packed texels
      std::optional<Window> wk, wv;
      if (D % 8 == 0) wk = d.window_packed8(k, kv_first, kv_count), wv = d.window_packed8(v, kv_first, kv_count);
      const bool packed = wk && wv;
      if (!packed) wk = d.window_vec4(k, kv_first, kv_count), wv = d.window_vec4(v, kv_first, kv_count);
      check(wq && wk && wv && wo, name(), ": q, k, v and the output must start on whole texels");
      const int64_t kt = packed ? 8 : 4;  // k and v elements a texel
      const int32_t row4 = i32(HD / 4), q4 = i32(q_per / 4), kv_row = i32(HD / kt);
      const int32_t kv_sb = shared_kv ? 0 : i32(k_per / kt);
      struct {
        int32_t Nq, Nk;
        int32_t q_off, q_sb, q_sn, k_off, k_sb, k_sn, v_off, v_sb, v_sn, o_off, o_sb, o_sn;
        float scale;
      } push{i32(Nq), i32(Nk), i32(wq->shift / 4), q4, row4, i32(wk->shift / kt), kv_sb, kv_row,
             i32(wv->shift / kt), kv_sb, kv_row, i32(wo->shift / 4), q4, row4, scale_};
      const int64_t tq = rows_queries(Nq, Nk, pinned_queries_);
      const uint32_t invocations = ceil_div(Nq, tq);
      d.dispatch(packed ? "attention_rows_h8" : "attention_rows",
                 {static_cast<uint32_t>(D / 4), static_cast<uint32_t>(tq), static_cast<uint32_t>(kRowsKeyBlock),
                  d.row_loop()},
                 {*wq, *wk, *wv}, *wo, push,
                 {ceil_div(invocations, 64), static_cast<uint32_t>(heads_), static_cast<uint32_t>(n)}, name());
    });
  }

 private:
  int heads_;
  float scale_;
  int pinned_queries_;
};

// Scores of queries [q0, q0 + Qc) of samples [b0, b0 + nb) against every key,
// softmax-normalised: output [nb, heads, Qc, Nk] fp32.
class ScoresNode : public Op {
 public:
  ScoresNode(int heads, float scale, int64_t b0, int64_t q0) : heads_(heads), scale_(scale), b0_(b0), q0_(q0) {}
  std::string name() const override { return "attention_scores"; }
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    return 2.0 * static_cast<double>(out.numel()) * static_cast<double>(in[0].shape[2] / heads_);
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &q = in[0], &k = in[1];
    const int64_t Nq = q.shape[1], Nk = k.shape[1], HD = q.shape[2], D = HD / heads_;
    const int64_t nb = out.shape[0], Qc = out.shape[2];
    const int64_t kv_sb = k.shape[0] == 1 ? 0 : Nk * HD;  // k's sample stride: 0 when shared
    // one GEMM batch over the larger of (heads, samples), a dispatch for each of the other.
    // Either way every output's sum runs in the same order, and the kernel is the same
    // (packed fp16 needs K = D % 8 == 0, and then every offset and stride is a multiple
    // of 8 in both): a member's bits do not depend on how many members share the call.
    const bool over_heads = heads_ >= nb;
    for (int64_t i = 0; i < (over_heads ? nb : heads_); ++i) {
      const int64_t b = over_heads ? i : 0, h = over_heads ? 0 : i;  // the first sample and head
      GemmSpec s;
      s.batch = over_heads ? heads_ : nb, s.M = Qc, s.N = Nk, s.K = D;
      s.a = {over_heads ? D : Nq * HD, HD, 1};  // Q[b, q0 + m, h * D + k]
      s.a_base = ((b0_ + b) * Nq + q0_) * HD + h * D;
      s.bm = {over_heads ? D : kv_sb, 1, HD};  // K[b, n, h * D + k] read as (k, n)
      s.b_base = (b0_ + b) * kv_sb + h * D;
      s.c = {over_heads ? Qc * Nk : heads_ * Qc * Nk, Nk, 1};  // scores [b, h, m, n]
      s.c_base = (b * heads_ + h) * Qc * Nk;
      s.alpha = scale_;
      record_gemm(d, "attention_qk", s, q, k, nullptr, nullptr, out);
    }
    // the softmax, one invocation per row, in place
    const uint64_t rows_total = static_cast<uint64_t>(nb * heads_ * Qc), row = static_cast<uint64_t>(Nk);
    for_chunks(rows_total, d.slices_per_binding(row, name()), [&](uint64_t first, uint64_t n) {
      // the same rows read and written as vec4 texels
      std::optional<Window> wx = d.window_vec4(out, first * row, n * row);
      check(wx.has_value(), name(), ": score rows are not texel-aligned");
      struct {
        int32_t rows, n4, x_off4, y_off4;
      } push{i32(n), i32(Nk / 4), i32(wx->shift / 4), i32(wx->shift / 4)};
      const uint32_t groups = ceil_div(n, 64);
      const uint32_t gx = std::min<uint32_t>(groups, d.limits().max_workgroup_count[0]);
      d.dispatch("softmax_rows", {}, {*wx}, *wx, push, {gx, ceil_div(groups, gx), 1}, "attention_softmax");
    });
  }

 private:
  int heads_;
  float scale_;
  int64_t b0_, q0_;
};

// P [nb, heads, Qc, Nk] times V: output [nb, Qc, heads * D], the rows of q's layout.
class ProbsTimesValuesNode : public Op {
 public:
  ProbsTimesValuesNode(int heads, int64_t b0) : heads_(heads), b0_(b0) {}
  std::string name() const override { return "attention_pv"; }
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    return 2.0 * static_cast<double>(out.numel()) * static_cast<double>(in[0].shape[3]);
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &probs = in[0], &v = in[1];
    const int64_t nb = probs.shape[0], Qc = probs.shape[2], Nk = probs.shape[3], HD = v.shape[2], D = HD / heads_;
    const int64_t kv_sb = v.shape[0] == 1 ? 0 : Nk * HD;  // v's sample stride: 0 when shared
    // batched as the scores are (ScoresNode)
    const bool over_heads = heads_ >= nb;
    for (int64_t i = 0; i < (over_heads ? nb : heads_); ++i) {
      const int64_t b = over_heads ? i : 0, h = over_heads ? 0 : i;
      GemmSpec s;
      s.batch = over_heads ? heads_ : nb, s.M = Qc, s.N = D, s.K = Nk;
      s.a = {over_heads ? Qc * Nk : heads_ * Qc * Nk, Nk, 1};  // P[b, h, m, k]
      s.a_base = (b * heads_ + h) * Qc * Nk;
      s.bm = {over_heads ? D : kv_sb, HD, 1};  // V[b, k, h * D + n]
      s.b_base = (b0_ + b) * kv_sb + h * D;
      s.c = {over_heads ? D : Qc * HD, HD, 1};  // out[b, m, h * D + n]
      s.c_base = b * Qc * HD + h * D;
      record_gemm(d, "attention_pv", s, probs, v, nullptr, nullptr, out);
    }
  }

 private:
  int heads_;
  int64_t b0_;
};

// Attention through GEMMs applies when the rows are whole texels and the softmax's
// three passes over a row stay under lavapipe's loop limit.
bool attention_via_gemm(int64_t head_dim, int64_t keys) {
  return head_dim % 4 == 0 && keys % 4 == 0 && keys >= 32 && 3 * (keys / 4) <= 60000;
}

// The fused rows kernel serves CPU devices where its unrolled loops stay small (head
// dimensions of whole texels up to 64: at 128, 4 queries an invocation ran no faster
// than the GEMMs and 2 slower) and its one counted loop, over key blocks, stays under
// lavapipe's loop limit.
bool attention_by_rows(const Graph& g, int64_t head_dim, int64_t keys) {
  return g.kernels().attention_rows && g.cpu_kernels() && head_dim % 4 == 0 && head_dim <= 64 && keys / kRowsKeyBlock < 60000;
}

Value attention_gemm(Graph& g, Value q, Value k, Value v, int heads, float scale, int64_t max_scores) {
  const int64_t B = q.dim(0), Nq = q.dim(1), Nk = k.dim(1), HD = q.dim(2);
  const int64_t per_query = heads * Nk;  // score elements of one query of one sample
  int64_t nb = 1, Qc = Nq;
  if (Nq * per_query <= max_scores) {
    nb = std::clamp<int64_t>(max_scores / (Nq * per_query), 1, B);
  } else {
    Qc = std::max<int64_t>(8, max_scores / per_query / 8 * 8);
  }
  std::vector<Value> samples;
  for (int64_t b0 = 0; b0 < B; b0 += nb) {
    const int64_t n = std::min(nb, B - b0);
    std::vector<Value> rows;
    for (int64_t q0 = 0; q0 < Nq; q0 += Qc) {
      const int64_t qc = std::min(Qc, Nq - q0);
      Value p = g.add(std::make_unique<ScoresNode>(heads, scale, b0, q0), {q, k}, {n, heads, qc, Nk}, DType::f32);
      rows.push_back(add_node<ProbsTimesValuesNode>(g, {p, v}, {n, qc, HD}, heads, b0));
    }
    samples.push_back(rows.size() == 1 ? rows[0] : concat(rows, 1));
  }
  return samples.size() == 1 ? samples[0] : concat(samples, 0);
}

}  // namespace

int64_t attention_keys_per_dispatch(int64_t head_dim) {
  // lavapipe's shader loop limiter ends an invocation's loops after 65535
  // iterations in all; a link costs about 2 * D per key plus 4 * D of set-up.
  const int64_t budget = 50000 - 4 * head_dim;
  return std::max<int64_t>(16, budget / (2 * head_dim + 1) / 16 * 16);
}

Value attention(Value q, Value k, Value v, int heads, std::optional<float> scale, int64_t max_score_elements) {
  Graph& g = graph_of("attention", {q, k, v});
  check(q.rank() == 3 && k.rank() == 3 && v.rank() == 3, "attention: q ", q.shape(), ", k ", k.shape(), ", v ",
        v.shape(), " must be [B, N, heads*D]");
  check(k.shape() == v.shape(), "attention: k ", k.shape(), " and v ", v.shape(), " differ");
  check((k.dim(0) == q.dim(0) || k.dim(0) == 1) && q.dim(2) == k.dim(2), "attention: q ", q.shape(), " and k ",
        k.shape(), " disagree in batch or width");
  check(heads >= 1 && q.dim(2) % heads == 0, "attention: width ", q.dim(2), " does not split into ", heads, " heads");
  const int64_t D = q.dim(2) / heads, Nk = k.dim(1);
  check(D <= 512, "attention: head dimension ", D, " exceeds 512");
  float s = scale ? *scale : static_cast<float>(1.0 / std::sqrt(static_cast<double>(D)));
  if (attention_by_rows(g, D, Nk)) return add_node<AttentionRowsNode>(g, {q, k, v}, q.shape(), heads, s,
                                                                    g.kernels().attention_queries);
  const bool units = g.kernels().coopmat && D <= kCoopmatMaxHeadDim;
  if (!units && attention_via_gemm(D, Nk))
    return attention_gemm(g, q, k, v, heads, s, max_score_elements > 0 ? max_score_elements : kScoreElementsPerChunk);
  const int64_t per = !units ? attention_keys_per_dispatch(D) : g.kernels().loop_limit ? kCoopmatLimitedKeys : Nk;
  Value state = q;  // placeholder input of the first link
  for (int64_t k0 = 0;; k0 += per) {
    const int64_t k1 = std::min(Nk, k0 + per);
    const bool first = k0 == 0, last = k1 == Nk;
    if (last) return add_node<AttentionNode>(g, {q, k, v, state}, q.shape(), heads, s, k0, k1, first, true);
    state = g.add(std::make_unique<AttentionNode>(heads, s, k0, k1, first, false), {q, k, v, state},
                  {q.dim(0), q.dim(1), heads, D + 2}, DType::f32);
  }
}

namespace ref {

HostTensor attention(const HostTensor& q, const HostTensor& k, const HostTensor& v, int heads,
                     std::optional<float> scale) {
  const int64_t B = q.shape[0], Nq = q.shape[1], Nk = k.shape[1], HD = q.shape[2], D = HD / heads;
  const double s = scale ? *scale : 1.0 / std::sqrt(static_cast<double>(D));
  HostTensor o(q.shape);
  std::vector<double> w(static_cast<size_t>(Nk));
  for (int64_t b = 0; b < B; ++b)
    for (int64_t h = 0; h < heads; ++h)
      for (int64_t i = 0; i < Nq; ++i) {
        const int64_t kb = k.shape[0] == 1 ? 0 : b;  // k and v shared by every sample
        double mx = -1e300, sum = 0;
        for (int64_t j = 0; j < Nk; ++j) {
          double d = 0;
          for (int64_t c = 0; c < D; ++c) d += double(q.data[(b * Nq + i) * HD + h * D + c]) * k.data[(kb * Nk + j) * HD + h * D + c];
          w[j] = d * s;
          mx = std::max(mx, w[j]);
        }
        for (int64_t j = 0; j < Nk; ++j) sum += (w[j] = std::exp(w[j] - mx));
        for (int64_t c = 0; c < D; ++c) {
          double acc = 0;
          for (int64_t j = 0; j < Nk; ++j) acc += w[j] * v.data[(kb * Nk + j) * HD + h * D + c];
          o.data[(b * Nq + i) * HD + h * D + c] = static_cast<float>(acc / sum);
        }
      }
  return o;
}

}  // namespace ref
}  // namespace diffcalib::ops
