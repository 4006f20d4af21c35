// 2-D convolution: implicit GEMM in shaders/conv2d/conv2d.comp (kernel size as
// specialization constants: the 3x3 loops unroll), 1x1 stride-1 through the GEMM,
// 3x3 through the vec4 kernel below (on CPU devices, outputs 4, 8 or 12 wide
// through shaders/conv2d/conv3x3_small.comp) or, in graphs built for CPU devices, as
// Winograd F(4x4, 3x3) (conv2d_winograd.cpp).
#include <algorithm>
#include <optional>
#include <string>
#include <vector>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

int64_t out_size(int64_t in, int64_t k, int stride, int pad_begin, int pad_end) {
  return (in + pad_begin + pad_end - k) / stride + 1;
}

class Conv2dNode : public Op {
 public:
  Conv2dNode(Conv2dParams p, bool bias, bool residual, float output_scale)
      : p_(p), bias_(bias), residual_(residual), output_scale_(output_scale) {}
  std::string name() const override { return "conv2d"; }
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    return 2.0 * static_cast<double>(out.numel()) * static_cast<double>(in[1].numel() / in[1].shape[0]);
  }

  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &x = in[0], &w = in[1];
    const TensorRef& bias = bias_ ? in[2] : in[0];
    const TensorRef& res = residual_ ? in[bias_ ? 3 : 2] : in[0];
    const int64_t B = x.shape[0], Ci = x.shape[1], H = x.shape[2], W = x.shape[3];
    const int64_t Co = w.shape[0], KH = w.shape[2], KW = w.shape[3];
    const int64_t OH = out.shape[2], OW = out.shape[3], npix = OH * OW;
    const int64_t ksize = Ci * KH * KW;
    if (d.coopmat()) return record_coopmat(d, in, out);
    const uint32_t tm = d.cpu_device() ? 8 : 4, tn = d.cpu_device() ? 8 : 4;
    // 64 invocations per workgroup; small images (the 4x4 level) put them on channels, not idle pixels
    uint32_t wg_x = 8;
    while (wg_x > 1 && static_cast<uint64_t>(wg_x / 2) * tn >= static_cast<uint64_t>(npix)) wg_x /= 2;
    const uint32_t wg_y = 64 / wg_x;

    // Chunks: several samples per dispatch when they fit, else one sample split by output channels.
    const uint64_t limit = d.max_binding_elements() - 64;
    const uint64_t x_per = static_cast<uint64_t>(Ci * H * W), y_per = static_cast<uint64_t>(Co * npix);
    check(x_per <= limit, "conv2d: one sample of the input ", x.shape, " exceeds the device's binding limit");
    int64_t batch_chunk = static_cast<int64_t>(std::max<uint64_t>(1, limit / std::max(x_per, y_per)));
    batch_chunk = std::min(batch_chunk, B);
    int64_t co_chunk = Co;
    if (y_per > limit || static_cast<uint64_t>(w.numel()) > limit) {
      batch_chunk = 1;
      co_chunk = static_cast<int64_t>(std::min(limit / static_cast<uint64_t>(npix), limit / static_cast<uint64_t>(ksize)));
      check(co_chunk >= 1, "conv2d: one output channel exceeds the device's binding limit");
    }
    for (int64_t b0 = 0; b0 < B; b0 += batch_chunk) {
      int64_t nb = std::min(batch_chunk, B - b0);
      for (int64_t c0 = 0; c0 < Co; c0 += co_chunk) {
        int64_t nc = std::min(co_chunk, Co - c0);
        Window wx = d.window(x, static_cast<uint64_t>(b0) * x_per, static_cast<uint64_t>(nb) * x_per);
        Window ww = d.window(w, static_cast<uint64_t>(c0 * ksize), static_cast<uint64_t>(nc * ksize));
        Window wbias = bias_ ? d.window(bias, static_cast<uint64_t>(c0), static_cast<uint64_t>(nc)) : d.window(bias, 0, 1);
        uint64_t yfirst = static_cast<uint64_t>(b0) * y_per + static_cast<uint64_t>(c0 * npix);
        uint64_t ycount = static_cast<uint64_t>((nb - 1)) * y_per + static_cast<uint64_t>(nc * npix);
        Window wy = d.window(out, yfirst, ycount);
        Window wr = residual_ ? d.window(res, yfirst, ycount) : d.window(res, 0, 1);
        struct {
          int32_t Ci, H, Wd, Co, OH, OW;
          int32_t sy, sx, py, px;
          int32_t x_off, x_sb, w_off, bias_off, r_off, y_off, y_sb;
          float div;
        } push{i32(Ci), i32(H), i32(W), i32(nc), i32(OH), i32(OW), p_.stride_h, p_.stride_w, p_.pad_h, p_.pad_w,
               i32(wx.shift), i32(x_per), i32(ww.shift), i32(wbias.shift), i32(wr.shift), i32(wy.shift),
               i32(y_per), output_scale_};
        std::array<uint32_t, 3> groups{ceil_div(npix, wg_x * tn), ceil_div(nc, wg_y * tm), static_cast<uint32_t>(nb)};
        d.dispatch("conv2d",
                   {wg_x, wg_y, tm, tn, static_cast<uint32_t>(KH), static_cast<uint32_t>(KW), bias_ ? 1u : 0u,
                    residual_ ? 1u : 0u},
                   {wx, ww, wbias, wr}, wy, push, groups, "conv2d");
      }
    }
  }

 private:
  // On matrix units: the GEMM of weights [Co, Ci KH KW] by the implicit im2col matrix
  // of each sample (conv_coopmat), in chunks of samples as the bindings allow.
  void record_coopmat(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const {
    const TensorRef &x = in[0], &w = in[1];
    const TensorRef& bias = bias_ ? in[2] : in[0];
    const TensorRef& res = residual_ ? in[bias_ ? 3 : 2] : in[0];
    const int64_t B = x.shape[0], Ci = x.shape[1], H = x.shape[2], W = x.shape[3];
    const int64_t Co = w.shape[0], KH = w.shape[2], KW = w.shape[3], OW = out.shape[3], npix = out.shape[2] * OW;
    const uint64_t x_per = static_cast<uint64_t>(Ci * H * W), y_per = static_cast<uint64_t>(Co * npix);
    const uint64_t limit = d.max_binding_elements() - 64;
    check(x_per <= limit && y_per <= limit && static_cast<uint64_t>(w.numel()) <= limit,
          "conv2d: one sample of ", x.shape, " to ", out.shape, " exceeds the device's binding limit");
    const int64_t chunk = std::min<int64_t>(B, static_cast<int64_t>(limit / std::max(x_per, y_per)));
    CoopmatConstants c = coopmat_constants(d, Co, npix, false);
    c.bias = bias_ ? 2 : 0, c.residual = residual_ ? 1 : 0;
    c.kh = static_cast<uint32_t>(KH), c.kw = static_cast<uint32_t>(KW);
    for (int64_t b0 = 0; b0 < B; b0 += chunk) {
      const int64_t nb = std::min(chunk, B - b0);
      Window wx = d.window(x, static_cast<uint64_t>(b0) * x_per, static_cast<uint64_t>(nb) * x_per);
      Window ww = d.whole(w);
      Window wbias = bias_ ? d.whole(bias) : d.window(bias, 0, 1);
      Window wy = d.window(out, static_cast<uint64_t>(b0) * y_per, static_cast<uint64_t>(nb) * y_per);
      Window wr = residual_ ? d.window(res, static_cast<uint64_t>(b0) * y_per, static_cast<uint64_t>(nb) * y_per)
                            : d.window(res, 0, 1);
      struct {
        GemmPush gemm;
        int32_t Ci, H, W, OW, sy, sx, py, px;  // conv_coopmat's own, after the GEMM's
      } push{{i32(Co), i32(npix), i32(Ci * KH * KW), i32(ww.shift), 0, i32(Ci * KH * KW), 1, i32(wx.shift),
              i32(x_per), 0, 0, i32(wy.shift), i32(y_per), i32(npix), 1, i32(wbias.shift), i32(wr.shift), 1.0f,
              output_scale_},
             i32(Ci), i32(H), i32(W), i32(OW), p_.stride_h, p_.stride_w, p_.pad_h, p_.pad_w};
      std::array<uint32_t, 3> groups{ceil_div(npix, c.tile_n()), ceil_div(Co, c.tile_m()), static_cast<uint32_t>(nb)};
      d.dispatch("conv_coopmat", c.words(), {ww, wx, wbias, wr}, wy, push, groups, "conv2d");
    }
  }

 public:

 private:
  Conv2dParams p_;
  bool bias_, residual_;
  float output_scale_;
};

constexpr int64_t kCpuChannelSlice = 128;

// The specialization constants of shaders/conv2d/conv3x3_vec4.comp, by constant_id.
struct Conv3x3Vec4Constants {
  uint32_t wg_x = 8, wg_y = 4;  // 0, 1: the workgroup
  uint32_t tn = 8;              // 2: pixels per tile row (8 or 4)
  uint32_t rows = 1;            // 3: output rows per tile
  uint32_t co4 = 2;             // 4: output channels an invocation, in fours
  uint32_t stride = 1;          // 5: 1 or 2
  uint32_t pad = 1;             // 6: top and left padding
  uint32_t pixel_major = 0;     // 7: each pixel's sums in registers over a channel's taps
  uint32_t r4 = 0;              // 8: binding 3 as vec4 texels
  uint32_t row_loop = 0;        // 9: ROW_LOOP (common.glsl)
  std::vector<uint32_t> words() const { return {wg_x, wg_y, tn, rows, co4, stride, pad, pixel_major, r4, row_loop}; }
};

// The specialization constants of shaders/conv2d/conv3x3_small.comp, by constant_id.
struct Conv3x3SmallConstants {
  uint32_t lanes = 8;     // 0: the workgroup (lanes over output channels)
  uint32_t wo = 4;        // 1: the output's width (4, 8 or 12)
  uint32_t tr = 4;        // 2: output rows a tile
  uint32_t stride = 1;    // 3
  uint32_t pad = 1;       // 4
  uint32_t cb = 1;        // 5: input channels a step
  uint32_t r4 = 1;        // 6: binding 3 as vec4 texels
  uint32_t row_loop = 0;  // 7: ROW_LOOP (common.glsl)
  std::vector<uint32_t> words() const { return {lanes, wo, tr, stride, pad, cb, r4, row_loop}; }
};

// Output channels in one block of the 3x3 kernel's weights: 16 (an invocation's
// most) where Co allows, else 8.
int64_t weight_block(int64_t Co) { return Co % 16 == 0 ? 16 : 8; }

// The output channels the vec4 kernel computes: Co rounded up to eights. The extra
// ones have zero weights and are never stored (a VAE's conv_out to 3 channels runs
// through this kernel rather than the generic one).
int64_t padded_channels(int64_t Co) { return (Co + 7) / 8 * 8; }

// A 3x3 weight parameter [Co, Ci, 3, 3] as the vec4 kernel reads it, made once per
// parameter: [Cp / BW, Ci * 9, BW], Cp = padded_channels(Co), BW = weight_block(Cp).
// The weights of one invocation's output channels over a slice of input channels are
// then one contiguous run, which the CPU's prefetch follows. nullopt when `w` is not a
// parameter; shape-only parameters give shape-only blocks.
std::optional<Value> blocked_weight(Value w) {
  Graph& g = *w.graph();
  if (g.value(g.storage_of(w.id())).kind != ValueKind::param) return std::nullopt;
  const int64_t Co = w.dim(0), taps = numel(w.shape()) / Co, Cp = padded_channels(Co), bw = weight_block(Cp);
  return derived_param(w, "^blocked", {Cp / bw, taps, bw}, [Co, taps, Cp, bw](const std::vector<float>& v) {
    std::vector<float> t(static_cast<size_t>(Cp * taps), 0.0f);  // channels Co .. Cp - 1: zeros
    for (int64_t co = 0; co < Co; ++co)
      for (int64_t k = 0; k < taps; ++k)
        t[static_cast<size_t>((co / bw * taps + k) * bw + co % bw)] = v[static_cast<size_t>(co * taps + k)];
    return t;
  });
}

// Weights (Ci x Co x 9) up to which conv3x3_small takes tiles of 16 pixels, not 32:
// lavapipe compiles the unrolled body at the first dispatch, and light convolutions
// (the shipped model's) win more compile time than the smaller tiles cost them
// (docs/lavapipe-kernels.md). SD-2.1's heavier weights keep 32.
constexpr int64_t kSmallConvLightWeights = int64_t{1} << 19;

// Output rows per tile of conv3x3_small (lanes on output channels, the pixels shared)
// for a stride-`stride` 3x3 convolution from Ci x H x W to Co x Ho x Wo on a CPU
// device, or 0 where the tiled kernel runs instead: a tile is up to 32 pixels (16
// where the weights are light, above), whole rows.
int64_t small_conv_tile_rows(int stride, int64_t Ci, int64_t H, int64_t W, int64_t Co, int64_t Ho, int64_t Wo) {
  if ((Wo != 4 && Wo != 8 && Wo != 12) || W != stride * Wo || H != stride * Ho) return 0;
  const int64_t pixels = Ci * Co * 9 <= kSmallConvLightWeights ? 16 : 32;
  int64_t tr = std::max<int64_t>(1, std::min<int64_t>(Ho, pixels / Wo));
  while (Ho % tr != 0) --tr;
  return tr;
}

// Input channels a step of conv3x3_small: 2 where they divide Ci and the output is
// wider than 4, else 1 (more gained nothing and compiled much slower; at 4x4 one runs
// as fast and compiles faster).
uint32_t small_channels_per_step(int64_t Ci, int64_t Wo) { return Wo > 4 && Ci % 2 == 0 ? 2 : 1; }

// 3x3, stride 1 or 2, over rows of whole vec4 texels (shaders/conv2d/conv3x3_vec4.comp), with
// the weights blocked once (blocked_weight). `pad` is the top and left padding.
class Conv3x3Vec4Node : public Op {
 public:
  Conv3x3Vec4Node(int stride, int pad, bool bias, bool residual, bool workspace, float output_scale)
      : stride_(stride), pad_(pad), bias_(bias), residual_(residual), workspace_(workspace),
        output_scale_(output_scale) {}
  std::string name() const override { return stride_ == 1 ? "conv2d_3x3" : "conv2d_3x3_s2"; }
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    return 2.0 * static_cast<double>(out.numel()) * static_cast<double>(in[1].shape[1]);
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &x = in[0], &wt = in[1];
    const TensorRef& bias = bias_ ? in[2] : in[0];
    const TensorRef& res = residual_ ? in[bias_ ? 3 : 2] : in[0];
    const TensorRef* acc = workspace_ ? &in.back() : nullptr;  // fp32, the output's shape
    const int64_t B = x.shape[0], Ci = x.shape[1], H = x.shape[2], W = x.shape[3], Co = out.shape[1];
    const int64_t Ho = out.shape[2], Wo = out.shape[3];
    const int64_t bw = wt.shape[2];  // channels per block of the weights (blocked_weight)
    const int64_t Cp = wt.shape[0] * bw;  // the channels computed: Co padded to eights
    const uint64_t x_per = static_cast<uint64_t>(Ci * H * W), y_per = static_cast<uint64_t>(Co * Ho * Wo);
    // a binding counts vec4 texels for x and the weights, elements for the output
    const uint64_t limit = d.max_binding_elements() - 64;
    check(x_per / 4 <= limit && y_per <= limit && static_cast<uint64_t>(wt.numel()) / 4 <= limit,
          "conv2d_3x3: one sample of ", x.shape, " -> ", out.shape, " exceeds the device's binding limit");
    const int64_t batch_chunk = std::max<int64_t>(1, std::min<int64_t>(B, static_cast<int64_t>(
                                                         std::min(limit * 4 / x_per, limit / y_per))));
    const uint32_t tn = Wo % 8 == 0 ? 8 : 4;
    // CPU devices: tiles of 4 rows x tn pixels x 8 channels where the samples of a
    // dispatch have at least 8 of them (lavapipe's 8 SIMD lanes must be 8 tiles that
    // share the weights' addresses), else single rows, of 16 channels where Co allows
    // (more FMAs a gathered fetch). GPUs keep single rows of 8 channels: 64
    // accumulators a thread would cost occupancy.
    const bool cpu = d.cpu_device();
    const uint32_t rows = cpu && ceil_div(Ho, 4) * (Wo / tn) * batch_chunk >= 8 ? 4 : 1;
    const uint32_t co4 = cpu && rows == 1 && Cp % 16 == 0 ? 4 : 2;
    const uint64_t tiles_per_image = static_cast<uint64_t>(ceil_div(Ho, rows)) * static_cast<uint64_t>(Wo / tn);
    // CPU devices, outputs 4, 8 or 12 wide (the U-Net's lowest levels): conv3x3_small,
    // whose lanes share the pixels and split the output channels; wider outputs gained
    // nothing from it.
    const int64_t small_rows = cpu ? small_conv_tile_rows(stride_, Ci, H, W, Co, Ho, Wo) : 0;
    // CPU devices: each output pixel's sums in registers over an input channel's taps
    // (PIXEL_MAJOR in conv3x3_vec4.comp); GPUs keep the other order, their sums are in
    // registers anyway.
    const bool pixel_major = cpu;
    for (int64_t b0 = 0; b0 < B; b0 += batch_chunk) {
      const int64_t nb = std::min(batch_chunk, B - b0);
      // 32 invocations per workgroup, on channels rather than idle tiles for small images
      const uint64_t tiles = tiles_per_image * static_cast<uint64_t>(nb);
      uint32_t wg_x = 8;
      while (wg_x > 1 && wg_x / 2 >= tiles) wg_x /= 2;
      const uint32_t wg_y = 32 / wg_x;
      auto wx = d.window_vec4(x, static_cast<uint64_t>(b0) * x_per, static_cast<uint64_t>(nb) * x_per);
      // Single-row tiles on CPU devices read fp16 weights packed, 8 halves a fetch (co4
      // is even). 4-row tiles keep vec4 fetches: packed, their 9 taps held unpacked
      // cost more than the fetches save.
      std::optional<Window> ww =
          cpu && rows == 1 ? d.window_packed8(wt, 0, static_cast<uint64_t>(wt.numel())) : std::nullopt;
      const bool packed = ww.has_value();
      const int64_t wper = packed ? 8 : 4;  // weights per texel
      if (!packed) ww = d.window_vec4(wt, 0, static_cast<uint64_t>(wt.numel()));
      check(wx && ww, "conv2d_3x3: operands are not texel-aligned (internal error)");
      const uint64_t y_first = static_cast<uint64_t>(b0) * y_per, y_count = static_cast<uint64_t>(nb) * y_per;
      Window wy = d.window(out, y_first, y_count);
      Window wb = bias_ ? d.whole(bias) : d.window(bias, 0, 1);
      Window wr = residual_ ? d.window(res, y_first, y_count) : d.window(res, 0, 1);
      // where the partial sums of the channel slices go: Y itself when it is fp32
      Window wp = acc ? d.window(*acc, y_first, y_count) : wy;
      // Y and the partial sums as vec4 texels where both windows start on one (rows are
      // whole texels): TN / 4 stores a tile row instead of TN
      std::optional<Window> wy4 = d.window_vec4(out, y_first, y_count);
      std::optional<Window> wp4 = acc ? d.window_vec4(*acc, y_first, y_count) : wy4;
      const bool o4 = wy4 && wp4;
      if (small_rows > 0 && wy4) {
        record_small(d, *wx, wt, bias, res, *wy4, b0, nb, small_rows, x.shape, out.shape);
        continue;
      }
      struct {
        int32_t Ci, H, Wd, Co;
        int32_t x_off4, x_sb4, w_off4, w_blk4;
        int32_t bias_off, r_off, y_off, y_sb;
        float div;
        int32_t samples, Ho, Wo;
        int32_t bias_on, residual_on;
        int32_t bw4;
      } push{i32(Ci), i32(H), i32(W), i32(Co), i32(wx->shift / 4), i32(x_per / 4), i32(ww->shift / wper),
             i32(Ci * 9 * bw / wper), i32(wb.shift),
             i32(wr.shift), i32(wy.shift), i32(y_per), output_scale_, i32(nb), i32(Ho), i32(Wo), 0, 0,
             i32(bw / 4)};
      std::array<uint32_t, 3> groups{ceil_div(tiles, wg_x), ceil_div(Cp / (4 * co4), wg_y), 1};
      // CPU devices: input channels in slices of kCpuChannelSlice, each dispatch adding
      // to the partial sums, so the slice's weights and input rows stay in cache. The
      // sums stay fp32: an fp16 Y gets them from the workspace in the last slice, and
      // without a workspace takes all channels at once. Not for 64 pixels or fewer a
      // dispatch, whose weights stream once either way.
      const bool sliced = d.cpu_device() && Ci > kCpuChannelSlice && nb * Ho * Wo > 64 &&
                          (out.dtype == DType::f32 || acc);
      const int64_t cc = sliced ? kCpuChannelSlice : Ci;
      for (int64_t c0 = 0; c0 < Ci; c0 += cc) {
        const bool first = c0 == 0, last = c0 + cc >= Ci;
        const Window& target = o4 ? (last ? *wy4 : *wp4) : (last ? wy : wp);
        auto p = push;
        p.Ci = i32(std::min(cc, Ci - c0));
        p.x_off4 = i32(wx->shift / 4 + c0 * H * W / 4);
        p.w_off4 = i32((ww->shift + c0 * 9 * bw) / wper);  // within each block
        p.div = last ? output_scale_ : 1.0f;
        p.y_off = i32(target.shift);
        p.bias_on = first && bias_ ? 1 : 0;
        p.residual_on = !first || residual_ ? 1 : 0;
        // what binding 3 holds: the residual in the first slice, the partial sums after;
        // with vec4 outputs as vec4 texels where the window allows (one fetch for four),
        // x where nothing is added, so that every slice can share one pipeline
        const Window& r = first ? wr : wp;
        std::optional<Window> r4;
        if (o4) r4 = first ? (residual_ ? d.window_vec4(res, y_first, y_count) : wx) : wp4;
        if (r4) p.r_off = i32(r4->shift);
        else if (!first) p.r_off = i32(wp.shift);
        const char* shader = packed ? (o4 ? "conv3x3_h8_o4" : "conv3x3_h8") : (o4 ? "conv3x3_vec4_o4" : "conv3x3_vec4");
        Conv3x3Vec4Constants c;
        c.wg_x = wg_x, c.wg_y = wg_y, c.tn = tn, c.rows = rows, c.co4 = co4;
        c.stride = static_cast<uint32_t>(stride_), c.pad = static_cast<uint32_t>(pad_);
        c.pixel_major = pixel_major ? 1u : 0u, c.r4 = r4 ? 1u : 0u, c.row_loop = d.row_loop();
        d.dispatch(shader, c.words(), {*wx, *ww, wb, r4 ? *r4 : r}, target, p, groups, name());
      }
    }
  }

 private:
  // Samples [b0, b0 + nb) through conv3x3_small: one workgroup a tile of tr rows,
  // 8 output channels a lane, every input channel in one dispatch.
  // wx, wy: the samples' windows of x and Y as vec4 texels (record's).
  void record_small(Dispatcher& d, const Window& wx, const TensorRef& wt, const TensorRef& bias,
                    const TensorRef& res, const Window& wy, int64_t b0, int64_t nb, int64_t tr, const Shape& xs,
                    const Shape& ys) const {
    const int64_t Ci = xs[1], H = xs[2], W = xs[3], Co = ys[1], Ho = ys[2], Wo = ys[3];
    const int64_t bw = wt.shape[2], Cp = wt.shape[0] * bw;
    const uint64_t x_per = static_cast<uint64_t>(Ci * H * W), y_per = static_cast<uint64_t>(Co * Ho * Wo);
    std::optional<Window> ww = d.window_packed8(wt, 0, static_cast<uint64_t>(wt.numel()));
    const bool packed = ww.has_value();
    const int64_t wper = packed ? 8 : 4;
    if (!packed) ww = d.window_vec4(wt, 0, static_cast<uint64_t>(wt.numel()));
    check(ww.has_value(), "conv2d_3x3: weights are not texel-aligned (internal error)");
    const uint64_t y_first = static_cast<uint64_t>(b0) * y_per, y_count = static_cast<uint64_t>(nb) * y_per;
    Window wb = bias_ ? d.whole(bias) : d.window(bias, 0, 1);
    // the residual as vec4 texels where its window starts on one; without a residual
    // the binding holds x the same way, so both share a pipeline
    const std::optional<Window> wr4 = residual_ ? d.window_vec4(res, y_first, y_count) : std::optional<Window>(wx);
    const Window wr = wr4 ? *wr4 : d.window(res, y_first, y_count);
    struct {
      int32_t Ci, H, Co, Cp;
      int32_t x_off4, x_sb4, w_off4, w_blk4;
      int32_t bias_off, r_off, y_off, y_sb;
      float div;
      int32_t bias_on, residual_on;
      int32_t bw;
    } push{i32(Ci), i32(H), i32(Co), i32(Cp), i32(wx.shift / 4), i32(x_per / 4), i32(ww->shift / wper),
           i32(Ci * 9 * bw / wper), i32(wb.shift), i32(wr.shift), i32(wy.shift), i32(y_per), output_scale_,
           bias_ ? 1 : 0, residual_ ? 1 : 0, i32(bw)};
    constexpr uint32_t kLanes = 8;
    // bias, residual and the weights' block width as push constants: one pipeline (one
    // compile) for all their combinations (conv3x3_small.comp)
    Conv3x3SmallConstants c;
    c.lanes = kLanes, c.wo = static_cast<uint32_t>(Wo), c.tr = static_cast<uint32_t>(tr);
    c.stride = static_cast<uint32_t>(stride_), c.pad = static_cast<uint32_t>(pad_);
    c.cb = small_channels_per_step(Ci, Wo), c.r4 = wr4 ? 1u : 0u, c.row_loop = d.row_loop();
    d.dispatch(packed ? "conv3x3_small_h8" : "conv3x3_small", c.words(), {wx, *ww, wb, wr}, wy, push,
               {ceil_div(static_cast<uint64_t>(Cp / 8), kLanes), static_cast<uint32_t>(Ho / tr), static_cast<uint32_t>(nb)},
               name());
  }

  int stride_, pad_;
  bool bias_, residual_, workspace_;
  float output_scale_;
};

}  // namespace

Value conv2d(Value x, Value weight, Value bias, const Conv2dParams& p, Value residual, float output_scale) {
  Graph& g = graph_of("conv2d", {x, weight, bias, residual});
  check(x.rank() == 4, "conv2d: input must be [B, C, H, W], got ", x.shape());
  check(weight.rank() == 4, "conv2d: weight must be [Co, Ci, KH, KW], got ", weight.shape());
  check(weight.dim(1) == x.dim(1), "conv2d: input ", x.shape(), " has ", x.dim(1), " channels, weight ",
        weight.shape(), " expects ", weight.dim(1));
  check(p.stride_h >= 1 && p.stride_w >= 1 && p.pad_h >= 0 && p.pad_w >= 0 && p.bottom() >= 0 && p.right() >= 0,
        "conv2d: invalid stride or padding");
  if (bias) check(bias.rank() == 1 && bias.dim(0) == weight.dim(0), "conv2d: bias ", bias.shape(), " for weight ",
                  weight.shape());
  const int64_t OH = out_size(x.dim(2), weight.dim(2), p.stride_h, p.pad_h, p.bottom());
  const int64_t OW = out_size(x.dim(3), weight.dim(3), p.stride_w, p.pad_w, p.right());
  check(OH >= 1 && OW >= 1, "conv2d: kernel ", weight.shape(), " is larger than the padded input ", x.shape());
  check(weight.dim(2) <= 7 && weight.dim(3) <= 7, "conv2d: kernels larger than 7x7 are not supported");
  Shape out{x.dim(0), weight.dim(0), OH, OW};
  if (residual) check(residual.shape() == out, "conv2d: residual ", residual.shape(), " does not match the output ", out);
  if (weight.dim(2) == 1 && weight.dim(3) == 1 && p.stride_h == 1 && p.stride_w == 1 && p.pad_h == 0 && p.pad_w == 0 &&
      p.bottom() == 0 && p.right() == 0)
    return conv1x1_as_gemm(x, weight, bias, residual, output_scale);
  // the vec4 kernel: 3x3, stride 1 with padding 1, or stride 2 with padding 1 or the VAE's
  // (0, 1, 0, 1); input and output rows of whole texels; output channels in eights,
  // padded where they are not
  const int s = p.stride_h, pad = p.pad_h;
  // on matrix units every other convolution is one implicit GEMM (Conv2dNode)
  const bool fast = !g.kernels().coopmat && weight.dim(2) == 3 && weight.dim(3) == 3 && p.stride_w == s && p.pad_w == pad &&
                    p.bottom() == 1 && p.right() == 1 && (s == 1 ? pad == 1 : s == 2 && (pad == 0 || pad == 1)) &&
                    x.dim(3) % 4 == 0 && OW % 4 == 0;
  if (fast && s == 1)
    if (std::optional<Value> y = winograd_conv3x3(x, weight, bias, residual, output_scale)) return *y;
  std::optional<Value> wt = fast ? blocked_weight(weight) : std::nullopt;
  std::vector<Value> inputs{x, wt ? *wt : weight};
  if (bias) inputs.push_back(bias);
  if (residual) inputs.push_back(residual);
  if (wt) {
    // fp16 outputs over 4 or more CPU slices of channels: fp32 partial sums. GPUs take
    // every channel at once and leave it unused; at 512 channels and more (the U-Net's
    // lower levels) it fits between other tensors (SD-2.1, 768x768 x 10 members: the
    // plans of `diffcalib info` do not move). Fewer channels gain little from slices.
    // Not where CPU devices take conv3x3_small, which never slices (without a workspace
    // the tiled kernel takes every channel at once, so a graph run elsewhere is right).
    const bool small = g.cpu_kernels() && small_conv_tile_rows(s, x.dim(1), x.dim(2), x.dim(3), weight.dim(0), OH, OW) > 0;
    const bool ws = g.activation_dtype() == DType::f16 && x.dim(1) >= 4 * kCpuChannelSlice && !small;
    if (ws) inputs.push_back(workspace(g, out, DType::f32));
    return add_node<Conv3x3Vec4Node>(g, inputs, out, s, pad, static_cast<bool>(bias), static_cast<bool>(residual), ws,
                                     output_scale);
  }
  return add_node<Conv2dNode>(g, inputs, out, p, static_cast<bool>(bias), static_cast<bool>(residual), output_scale);
}

namespace ref {

HostTensor conv2d(const HostTensor& x, const HostTensor& w, const HostTensor* bias, const Conv2dParams& p,
                  const HostTensor* residual, float output_scale) {
  const int64_t B = x.shape[0], Ci = x.shape[1], H = x.shape[2], W = x.shape[3];
  const int64_t Co = w.shape[0], KH = w.shape[2], KW = w.shape[3];
  const int64_t OH = out_size(H, KH, p.stride_h, p.pad_h, p.bottom()), OW = out_size(W, KW, p.stride_w, p.pad_w, p.right());
  HostTensor y({B, Co, OH, OW});
  for (int64_t b = 0; b < B; ++b)
    for (int64_t co = 0; co < Co; ++co)
      for (int64_t oy = 0; oy < OH; ++oy)
        for (int64_t ox = 0; ox < OW; ++ox) {
          double acc = bias ? bias->data[co] : 0.0;
          for (int64_t ci = 0; ci < Ci; ++ci)
            for (int64_t ky = 0; ky < KH; ++ky) {
              int64_t iy = oy * p.stride_h - p.pad_h + ky;
              if (iy < 0 || iy >= H) continue;
              for (int64_t kx = 0; kx < KW; ++kx) {
                int64_t ix = ox * p.stride_w - p.pad_w + kx;
                if (ix < 0 || ix >= W) continue;
                acc += double(w.data[((co * Ci + ci) * KH + ky) * KW + kx]) * x.data[((b * Ci + ci) * H + iy) * W + ix];
              }
            }
          size_t o = static_cast<size_t>(((b * Co + co) * OH + oy) * OW + ox);
          if (residual) acc += residual->data[o];
          y.data[o] = static_cast<float>(acc / output_scale);
        }
  return y;
}

}  // namespace ref
}  // namespace diffcalib::ops
