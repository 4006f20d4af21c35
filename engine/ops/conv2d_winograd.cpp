// 3x3 stride-1 convolutions as Winograd F(4x4, 3x3) (Lavin and Gray, 2016) for
// graphs built for CPU devices: each 4x4 output tile costs 36 products per
// channel pair instead of 144. Three stages per chunk of tiles, each a dispatch
// (or the GEMM's): shaders/winograd_in.comp transforms the input tiles into
// V [36, tiles, Ci]; 36 GEMMs V[xi] U[xi] give M [36, tiles, Co]
// (detail::record_gemm, the vec4 kernel reading U along Co); shaders/winograd_out.comp
// transforms M back and adds bias and residual. U = G g G^T is computed once per
// parameter on the host, [36, Ci, Co]: 4x the weights of the direct kernel.
#include <algorithm>
#include <string>

#include "engine/ops/op_util.h"

namespace diffcalib::ops::detail {

namespace {

// Elements one chunk's V or M may hold: 64 MiB in fp32, within one binding of
// every device we run on (lavapipe: 128 MiB). Larger convolutions run in chunks of
// tiles, which may end inside a sample.
constexpr int64_t kChunkElements = int64_t{1} << 24;

// G of F(4x4, 3x3)
constexpr double kG[6][3] = {{1.0 / 4, 0, 0},
                             {-1.0 / 6, -1.0 / 6, -1.0 / 6},
                             {-1.0 / 6, 1.0 / 6, -1.0 / 6},
                             {1.0 / 24, 1.0 / 12, 1.0 / 6},
                             {1.0 / 24, -1.0 / 12, 1.0 / 6},
                             {0, 0, 1}};

// The transformed weights of a parameter w [Co, Ci, 3, 3]: U [36, Ci, Co] with
// U[6i + j][ci][co] = (G w[co][ci] G^T)[i][j], made once per parameter.
Value winograd_weight(Value w) {
  const int64_t Co = w.dim(0), Ci = w.dim(1);
  return derived_param(w, "^winograd", {36, Ci, Co}, [Co, Ci](const std::vector<float>& v) {
    std::vector<float> u(static_cast<size_t>(36 * Ci * Co));
    for (int64_t co = 0; co < Co; ++co)
      for (int64_t ci = 0; ci < Ci; ++ci) {
        const float* k = &v[static_cast<size_t>((co * Ci + ci) * 9)];
        double gk[6][3];  // G k
        for (int i = 0; i < 6; ++i)
          for (int c = 0; c < 3; ++c) gk[i][c] = kG[i][0] * k[c] + kG[i][1] * k[3 + c] + kG[i][2] * k[6 + c];
        for (int i = 0; i < 6; ++i)
          for (int j = 0; j < 6; ++j)
            u[static_cast<size_t>(((i * 6 + j) * Ci + ci) * Co + co)] =
                static_cast<float>(gk[i][0] * kG[j][0] + gk[i][1] * kG[j][1] + gk[i][2] * kG[j][2]);
      }
    return u;
  });
}

class WinogradConvNode : public Op {
 public:
  WinogradConvNode(bool bias, bool residual, float output_scale)
      : bias_(bias), residual_(residual), output_scale_(output_scale) {}
  std::string name() const override { return "conv2d_3x3_winograd"; }
  // the direct convolution's count, so GFLOP/s compare with it
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    return 2.0 * static_cast<double>(out.numel()) * static_cast<double>(in[1].shape[1]) * 9.0;
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &x = in[0], &u = in[1];
    const TensorRef& bias = bias_ ? in[2] : in[0];
    const TensorRef& res = residual_ ? in[bias_ ? 3 : 2] : in[0];
    const TensorRef &v = in[in.size() - 2], &m = in[in.size() - 1];  // workspaces [36, chunk tiles, C]
    const int64_t B = x.shape[0], Ci = x.shape[1], H = x.shape[2], W = x.shape[3], Co = out.shape[1];
    const int64_t tiles_x = W / 4, tiles = (H / 4) * tiles_x;
    const uint64_t x_per = static_cast<uint64_t>(Ci * H * W), y_per = static_cast<uint64_t>(Co * H * W);
    // Tiles per chunk: as many as the workspaces hold and the device's bindings take (V
    // and M are bound as vec4 texels by the transforms and as scalars by the GEMM); a
    // chunk may end inside a sample. Samples per window of x and y: those of a chunk,
    // at least one, as many as a binding takes.
    const uint64_t limit = d.max_binding_elements() - 64;
    const auto fit = [limit](uint64_t per_item) { return static_cast<int64_t>(limit / per_item); };
    const int64_t chunk = std::min<int64_t>(v.shape[1], fit(static_cast<uint64_t>(36 * std::max(Ci, Co))));
    const int64_t per_window = std::min<int64_t>(std::max<int64_t>(1, chunk / tiles), fit(std::max(x_per, y_per)));
    check(chunk >= 1 && per_window >= 1, name(), ": one sample of ", x.shape, " -> ", out.shape,
          " exceeds the device's binding limit");
    for (int64_t b0 = 0; b0 < B; b0 += per_window) {
      const int64_t nb = std::min(per_window, B - b0);
      auto wx = d.window_vec4(x, static_cast<uint64_t>(b0) * x_per, static_cast<uint64_t>(nb) * x_per);
      auto wy = d.window_vec4(out, static_cast<uint64_t>(b0) * y_per, static_cast<uint64_t>(nb) * y_per);
      std::optional<Window> wr = residual_ ? d.window_vec4(res, static_cast<uint64_t>(b0) * y_per,
                                                           static_cast<uint64_t>(nb) * y_per)
                                           : d.window_vec4(res, 0, 4);
      for (int64_t t0 = 0; t0 < nb * tiles; t0 += chunk) {
        record_chunk(d, u, bias, v, m, *wx, *wy, *wr, Ci, H, W, Co, t0, std::min(chunk, nb * tiles - t0));
      }
    }
  }

 private:
  // Tiles [t0, t0 + nt) of the samples in windows wx and wy (tile t of sample b is b * tiles + t).
  void record_chunk(Dispatcher& d, const TensorRef& u, const TensorRef& bias, const TensorRef& v, const TensorRef& m,
                    const Window& wx, const Window& wy, const Window& wr, int64_t Ci, int64_t H, int64_t W, int64_t Co,
                    int64_t t0, int64_t nt) const {
    const int64_t tiles_x = W / 4, tiles = (H / 4) * tiles_x;
    auto wv = d.window_vec4(v, 0, static_cast<uint64_t>(36 * nt * Ci));
    auto wm = d.window_vec4(m, 0, static_cast<uint64_t>(36 * nt * Co));
    check(wv && wm, name(), ": workspaces are not texel-aligned (internal error)");
    struct {
      int32_t Ci, H, Wd, tiles_x, tiles, t0, nt, x_off4, x_sb4, v_off4;
    } pin{i32(Ci), i32(H), i32(W), i32(tiles_x), i32(tiles), i32(t0), i32(nt), i32(wx.shift / 4), i32(Ci * H * W / 4),
          i32(wv->shift / 4)};
    d.dispatch("winograd_in", {}, {wx}, *wv, pin, {ceil_div(Ci / 4, 8), ceil_div(nt, 8), 1}, name() + "_in");

    GemmSpec s;
    s.batch = 36, s.M = nt, s.N = Co, s.K = Ci;
    s.a = {nt * Ci, Ci, 1};
    s.bm = {Ci * Co, Co, 1};
    s.c = {nt * Co, Co, 1};
    record_gemm(d, name(), s, v, u, nullptr, nullptr, m);

    Window wb = bias_ ? d.whole(bias) : d.window(bias, 0, 1);
    struct {
      int32_t Co, H, Wd, tiles_x, tiles, t0, nt, m_off4, y_off4, y_sb4, r_off4, bias_off;
      float div;
    } pout{i32(Co), i32(H), i32(W), i32(tiles_x), i32(tiles), i32(t0), i32(nt), i32(wm->shift / 4),
           i32(wy.shift / 4), i32(Co * H * W / 4), i32(wr.shift / 4), i32(wb.shift), output_scale_};
    d.dispatch("winograd_out", {bias_ ? 1u : 0u, residual_ ? 1u : 0u}, {*wm, wb, wr}, wy, pout,
               {ceil_div(Co / 4, 8), ceil_div(nt, 8), 1}, name() + "_out");
  }

  bool bias_, residual_;
  float output_scale_;
};

}  // namespace

std::optional<Value> winograd_conv3x3(Value x, Value weight, Value bias, Value residual, float output_scale) {
  Graph& g = *x.graph();
  static const bool enabled = kernel_switch_on("DIFFCALIB_WINOGRAD");
  const int64_t B = x.dim(0), Ci = x.dim(1), H = x.dim(2), W = x.dim(3), Co = weight.dim(0);
  const ValueInfo& w = g.value(g.storage_of(weight.id()));
  const int64_t tiles = (H / 4) * (W / 4);
  // Where it pays on lavapipe (`bench --op conv`, README's Performance section): 64
  // tiles a sample or more (the GEMMs' rows: fewer, and the 4x weights stream from
  // memory with too little reuse; SD-2.1's 16x16 level of one sample gains 0-10 %),
  // 128 channels or more (64 gain nothing), at most 640 output channels (the weights
  // grow 4x). Not counted over the batch: a member's bits must not depend on how many
  // members share its U-Net call (the memory plan's member batches). fp32 graphs only:
  // U rounded to fp16 is off by 4e-3 of the output's range, and fp16 graphs are there
  // to halve memory, which 4x the weights would undo.
  const bool applies = enabled && g.cpu_kernels() && g.activation_dtype() == DType::f32 && w.dtype == DType::f32 &&
                       w.kind == ValueKind::param && H % 4 == 0 && W % 4 == 0 && tiles >= 64 && Ci % 4 == 0 &&
                       Co % 4 == 0 && std::min(Ci, Co) >= 128 && Co <= 640;
  if (!applies) return std::nullopt;
  // the workspaces: as many tiles as kChunkElements holds (242 at 1920 input channels, the most of SD-2.1 here)
  const int64_t chunk = std::min(B * tiles, kChunkElements / (36 * std::max(Ci, Co)));
  std::vector<Value> inputs{x, winograd_weight(weight)};
  if (bias) inputs.push_back(bias);
  if (residual) inputs.push_back(residual);
  inputs.push_back(workspace(g, {36, chunk, Ci}, DType::f32));
  inputs.push_back(workspace(g, {36, chunk, Co}, DType::f32));
  return add_node<WinogradConvNode>(g, inputs, {B, Co, H, W}, static_cast<bool>(bias), static_cast<bool>(residual),
                                    output_scale);
}

}  // namespace diffcalib::ops::detail
