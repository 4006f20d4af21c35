// 3x3 stride-1 convolutions as Winograd convolutions (Lavin and Gray, 2016) for
// graphs built for CPU devices: F(4x4, 3x3), each 4x4 output tile costing 36
// products per channel pair instead of 144, and for images with too few such tiles
// F(2x2, 3x3), 16 products a 2x2 tile instead of 36. Three stages per chunk of
// tiles, each a dispatch (or the GEMM's): shaders/conv2d/winograd_in.comp (winograd2_in)
// transforms the input tiles into V [n, tiles, Ci] (n = 36 or 16); n GEMMs
// V[xi] U[xi] give M [n, tiles, Co] (detail::record_gemm, the vec4 kernel reading U
// along Co); shaders/conv2d/winograd_out.comp (winograd2_out) transforms M back and adds
// bias and residual. U = G g G^T is computed once per parameter on the host,
// [n, Ci, Co]: 4x (F(4x4)) or 16/9 (F(2x2)) the weights of the direct kernel.
#include <algorithm>
#include <string>

#include "engine/ops/op_util.h"

namespace diffcalib::ops::detail {

namespace {

// Elements one chunk's V or M may hold: 64 MiB in fp32, within one binding of
// every device we run on (lavapipe: 128 MiB). Larger convolutions run in chunks of
// tiles, which may end inside a sample.
constexpr int64_t kChunkElements = int64_t{1} << 24;

// G of F(4x4, 3x3) and of F(2x2, 3x3), rows past the tile's alpha unused
constexpr double kG4[6][3] = {{1.0 / 4, 0, 0},
                              {-1.0 / 6, -1.0 / 6, -1.0 / 6},
                              {-1.0 / 6, 1.0 / 6, -1.0 / 6},
                              {1.0 / 24, 1.0 / 12, 1.0 / 6},
                              {1.0 / 24, -1.0 / 12, 1.0 / 6},
                              {0, 0, 1}};
constexpr double kG2[6][3] = {{1, 0, 0}, {0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0, 0, 1}};

// F(m x m, 3x3): output tiles of m x m from input patches of alpha x alpha, n =
// alpha^2 products a tile and channel pair
struct WinogradTile {
  int m;
  int alpha() const { return m + 2; }
  int n() const { return alpha() * alpha(); }
  const double (&g() const)[6][3] { return m == 4 ? kG4 : kG2; }
};

// The transformed weights of a parameter w [Co, Ci, 3, 3]: U [n, Ci, Co] with
// U[alpha i + j][ci][co] = (G w[co][ci] G^T)[i][j], made once per parameter.
Value winograd_weight(Value w, WinogradTile f) {
  const int64_t Co = w.dim(0), Ci = w.dim(1);
  const int a = f.alpha();
  return derived_param(w, f.m == 4 ? "^winograd" : "^winograd2", {f.n(), Ci, Co},
                       [Co, Ci, a, f](const std::vector<float>& v) {
    const auto& G = f.g();
    std::vector<float> u(static_cast<size_t>(a * a * Ci * Co));
    for (int64_t co = 0; co < Co; ++co)
      for (int64_t ci = 0; ci < Ci; ++ci) {
        const float* k = &v[static_cast<size_t>((co * Ci + ci) * 9)];
        double gk[6][3];  // G k
        for (int i = 0; i < a; ++i)
          for (int c = 0; c < 3; ++c) gk[i][c] = G[i][0] * k[c] + G[i][1] * k[3 + c] + G[i][2] * k[6 + c];
        for (int i = 0; i < a; ++i)
          for (int j = 0; j < a; ++j)
            u[static_cast<size_t>(((i * a + j) * Ci + ci) * Co + co)] =
                static_cast<float>(gk[i][0] * G[j][0] + gk[i][1] * G[j][1] + gk[i][2] * G[j][2]);
      }
    return u;
  }, DType::f32);
}

class WinogradConvNode : public Op {
 public:
  WinogradConvNode(WinogradTile f, bool bias, bool residual, float output_scale)
      : f_(f), bias_(bias), residual_(residual), output_scale_(output_scale) {}
  std::string name() const override { return f_.m == 4 ? "conv2d_3x3_winograd" : "conv2d_3x3_winograd2"; }
  // the direct convolution's count, so GFLOP/s compare with it
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    return 2.0 * static_cast<double>(out.numel()) * static_cast<double>(in[1].shape[1]) * 9.0;
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &x = in[0], &u = in[1];
    const TensorRef& bias = bias_ ? in[2] : in[0];
    const TensorRef& res = residual_ ? in[bias_ ? 3 : 2] : in[0];
    const TensorRef &v = in[in.size() - 2], &m = in[in.size() - 1];  // workspaces [n, chunk tiles, C]
    const int64_t B = x.shape[0], Ci = x.shape[1], H = x.shape[2], W = x.shape[3], Co = out.shape[1];
    const int64_t tiles = ceil_div(H, f_.m) * (W / f_.m);
    const uint64_t x_per = static_cast<uint64_t>(Ci * H * W), y_per = static_cast<uint64_t>(Co * H * W);
    // Tiles per chunk: as many as the workspaces hold and the device's bindings take (V
    // and M are bound as vec4 texels by the transforms and as scalars by the GEMM); a
    // chunk may end inside a sample. F(2x2) takes its tiles in pairs side by side (one
    // texel of output columns), so its chunks are even; a sample's tiles are (W / 2 is
    // even). Samples per window of x and y: those of a chunk, at least one, as many as
    // a binding takes.
    const uint64_t limit = d.max_binding_elements() - 64;
    const auto fit = [limit](uint64_t per_item) { return static_cast<int64_t>(limit / per_item); };
    int64_t chunk = std::min<int64_t>(v.shape[1], fit(static_cast<uint64_t>(f_.n() * std::max(Ci, Co))));
    if (f_.m == 2) chunk -= chunk % 2;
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
    const int64_t tiles_x = W / f_.m, tiles = ceil_div(H, f_.m) * tiles_x, n = f_.n();
    auto wv = d.window_vec4(v, 0, static_cast<uint64_t>(n * nt * Ci));
    auto wm = d.window_vec4(m, 0, static_cast<uint64_t>(n * nt * Co));
    check(wv && wm, name(), ": workspaces are not texel-aligned (internal error)");
    // an invocation of the transforms takes one tile (F(4x4)) or a pair of them (F(2x2))
    const uint32_t groups_y = ceil_div(nt, 8 * (4 / f_.m));
    const std::string in_kernel = f_.m == 4 ? "winograd_in" : "winograd2_in";
    const std::string out_kernel = f_.m == 4 ? "winograd_out" : "winograd2_out";
    struct {
      int32_t Ci, H, Wd, tiles_x, tiles, t0, nt, x_off4, x_sb4, v_off4;
    } pin{i32(Ci), i32(H), i32(W), i32(tiles_x), i32(tiles), i32(t0), i32(nt), i32(wx.shift / 4), i32(Ci * H * W / 4),
          i32(wv->shift / 4)};
    d.dispatch(in_kernel, {}, {wx}, *wv, pin, {ceil_div(Ci / 4, 8), groups_y, 1}, name() + "_in");

    GemmSpec s;
    s.batch = n, s.M = nt, s.N = Co, s.K = Ci;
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
    d.dispatch(out_kernel, {bias_ ? 1u : 0u, residual_ ? 1u : 0u}, {*wm, wb, wr}, wy, pout,
               {ceil_div(Co / 4, 8), groups_y, 1}, name() + "_out");
  }

  WinogradTile f_;
  bool bias_, residual_;
  float output_scale_;
};

}  // namespace

std::optional<Value> winograd_conv3x3(Value x, Value weight, Value bias, Value residual, float output_scale) {
  Graph& g = *x.graph();
  const int64_t B = x.dim(0), Ci = x.dim(1), H = x.dim(2), W = x.dim(3), Co = weight.dim(0);
  const ValueInfo& w = g.value(g.storage_of(weight.id()));
  // Where it pays on lavapipe (docs/lavapipe-kernels.md): 64 tiles a sample or more
  // and 128 channels or more. F(4x4) up to 640 output channels (its weights grow 4x),
  // else F(2x2) up to 1280 (16/9). Not counted over the batch: a member's bits must
  // not depend on how many members share its U-Net call. fp16 graphs too, with the
  // transformed weights and workspaces in fp32 (rounded to fp16 they lost 4e-3 of the
  // output's range). The memory plan turns both off where their weights do not fit.
  const bool possible = g.cpu_kernels() && g.winograd() && w.kind == ValueKind::param && W % 4 == 0 &&
                        Ci % 4 == 0 && Co % 4 == 0 && std::min(Ci, Co) >= 128 && Co <= 1280;
  if (!possible) return std::nullopt;
  // A last tile row that H does not fill reads zeros below the image and writes only
  // its rows within it (the SD VAE's decode tiles of 55 latent rows).
  const auto tiles_of = [H, W](int m) { return ceil_div(H, m) * (W / m); };
  std::optional<WinogradTile> f;
  if (tiles_of(4) >= 64 && Co <= 640) f = WinogradTile{4};
  else if (g.kernels().winograd2 && tiles_of(2) >= 64) f = WinogradTile{2};
  if (!f) return std::nullopt;
  const int64_t tiles = tiles_of(f->m);
  // the workspaces: as many tiles as kChunkElements holds (242 at 1920 input channels
  // for F(4x4), the most of SD-2.1 here), F(2x2)'s an even number
  int64_t chunk = std::min(B * tiles, kChunkElements / (f->n() * std::max(Ci, Co)));
  if (f->m == 2) chunk -= chunk % 2;
  std::vector<Value> inputs{x, winograd_weight(weight, *f)};
  if (bias) inputs.push_back(bias);
  if (residual) inputs.push_back(residual);
  inputs.push_back(workspace(g, {f->n(), chunk, Ci}, DType::f32));
  inputs.push_back(workspace(g, {f->n(), chunk, Co}, DType::f32));
  return add_node<WinogradConvNode>(g, inputs, {B, Co, H, W}, *f, static_cast<bool>(bias), static_cast<bool>(residual),
                                    output_scale);
}

}  // namespace diffcalib::ops::detail
