// Data movement: concatenation (shaders/layout/copy_slice.comp, one dispatch per input;
// copy_slice_vec4.comp for rows of whole texels) and nearest upsampling
// (shaders/layout/upsample_nearest.comp; upsample2x_vec4.comp for exactly 2x, even rows).
#include <cmath>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

class ConcatNode : public Op {
 public:
  explicit ConcatNode(int dim) : dim_(dim) {}
  std::string name() const override { return "concat"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    int64_t outer = 1, inner = 1;
    for (int i = 0; i < dim_; ++i) outer *= out.shape[i];
    for (size_t i = dim_ + 1; i < out.shape.size(); ++i) inner *= out.shape[i];
    const uint64_t inner_out = static_cast<uint64_t>(out.shape[dim_] * inner);
    uint64_t col = 0;
    for (const TensorRef& x : in) {
      const uint64_t inner_in = static_cast<uint64_t>(x.shape[dim_] * inner);
      auto copy = [&](uint64_t x_first, uint64_t rows, uint64_t cols, uint64_t y_first, uint64_t y_stride) {
        // rows of whole texels: the vec4 kernel
        auto wx4 = d.window_vec4(x, x_first, rows * cols);
        auto wy4 = d.window_vec4(out, y_first, (rows - 1) * y_stride + cols);
        if (cols % 4 == 0 && y_stride % 4 == 0 && wx4 && wy4) {
          struct {
            uint32_t n4, in4, out4, x_off4, y_off4;
          } push{u32(rows * cols / 4), u32(cols / 4), u32(y_stride / 4), wx4->shift / 4, wy4->shift / 4};
          d.dispatch("copy_slice_vec4", {}, {*wx4}, *wy4, push, d.groups_1d(rows * cols / 4, 64), name());
          return;
        }
        Window wx = d.window(x, x_first, rows * cols);
        Window wy = d.window(out, y_first, (rows - 1) * y_stride + cols);
        struct {
          uint32_t n, inner_in, inner_out, col, x_off, y_off;
        } push{u32(rows * cols), u32(cols), u32(y_stride), 0, wx.shift, wy.shift};
        d.dispatch("copy_slice", {}, {wx}, wy, push, d.groups_1d(rows * cols, 64), name());
      };
      const uint64_t room = d.max_binding_elements() - d.limits().min_texel_offset_alignment;
      if (inner_out <= room) {
        for_chunks(static_cast<uint64_t>(outer), room / inner_out, [&](uint64_t first, uint64_t n) {
          copy(first * inner_in, n, inner_in, first * inner_out + col, inner_out);
        });
      } else {  // one output row is larger than a binding: copy row by row, in column chunks
        for (uint64_t r = 0; r < static_cast<uint64_t>(outer); ++r)
          for_chunks(inner_in, room, [&](uint64_t c0, uint64_t n) {
            copy(r * inner_in + c0, 1, n, r * inner_out + col + c0, n);
          });
      }
      col += inner_in;
    }
  }

 private:
  int dim_;
};

class UpsampleNode : public Op {
 public:
  std::string name() const override { return "upsample_nearest"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const int64_t H = in[0].shape[2], W = in[0].shape[3], OH = out.shape[2], OW = out.shape[3];
    const uint64_t planes = static_cast<uint64_t>(out.shape[0] * out.shape[1]);
    const uint64_t in_plane = static_cast<uint64_t>(H * W), out_plane = static_cast<uint64_t>(OH * OW);
    // torch: scale = in / out as a float, src = min(floor(dst * scale), in - 1)
    const float sh = static_cast<float>(H) / static_cast<float>(OH), sw = static_cast<float>(W) / static_cast<float>(OW);
    for_chunks(planes, d.slices_per_binding(std::max(in_plane, out_plane), name()), [&](uint64_t first, uint64_t n) {
      // exactly 2x with even input rows: whole output texels (upsample2x_vec4.comp)
      auto wx4 = d.window_vec4(in[0], first * in_plane, n * in_plane);
      auto wy4 = d.window_vec4(out, first * out_plane, n * out_plane);
      if (OH == 2 * H && OW == 2 * W && W % 2 == 0 && wx4 && wy4) {
        struct {
          uint32_t n4, d4, W, x_off, y_off4;
        } push{u32(n * out_plane / 4), u32(OW / 4), u32(W), wx4->shift, wy4->shift / 4};
        d.dispatch("upsample2x_vec4", {}, {*wx4}, *wy4, push, d.groups_1d(n * out_plane / 4, 64), name());
        return;
      }
      Window wx = d.window(in[0], first * in_plane, n * in_plane), wy = d.window(out, first * out_plane, n * out_plane);
      struct {
        uint32_t n, H, W, OH, OW, x_off, y_off;
        float scale_h, scale_w;
      } push{u32(n * out_plane), u32(H), u32(W), u32(OH), u32(OW), wx.shift, wy.shift, sh, sw};
      d.dispatch("upsample_nearest", {}, {wx}, wy, push, d.groups_1d(n * out_plane, 64), name());
    });
  }
};

}  // namespace

Value concat(const std::vector<Value>& xs, int dim) {
  check(!xs.empty(), "concat: no inputs");
  Graph& g = graph_of("concat", {xs[0]});
  const int r = xs[0].rank();
  if (dim < 0) dim += r;
  check(dim >= 0 && dim < r, "concat: dimension ", dim, " of rank-", r, " tensors");
  Shape out = xs[0].shape();
  out[dim] = 0;
  for (const Value& x : xs) {
    check(x.graph() == &g, "concat: inputs come from different graphs");
    bool same = x.rank() == r;
    for (int i = 0; same && i < r; ++i) same = i == dim || x.dim(i) == xs[0].dim(i);
    check(same, "concat: ", x.shape(), " and ", xs[0].shape(), " differ outside dimension ", dim);
    out[dim] += x.dim(dim);
  }
  return add_node<ConcatNode>(g, xs, out, dim);
}

Value upsample_nearest(Value x, int64_t out_h, int64_t out_w) {
  Graph& g = graph_of("upsample_nearest", {x});
  check(x.rank() == 4, "upsample_nearest: input must be [B, C, H, W], got ", x.shape());
  check(out_h >= 1 && out_w >= 1, "upsample_nearest: invalid output size ", out_h, "x", out_w);
  return add_node<UpsampleNode>(g, {x}, {x.dim(0), x.dim(1), out_h, out_w});
}

namespace ref {

HostTensor concat(const std::vector<const HostTensor*>& xs, int dim) {
  Shape out = xs[0]->shape;
  if (dim < 0) dim += static_cast<int>(out.size());
  out[dim] = 0;
  for (auto* x : xs) out[dim] += x->shape[dim];
  int64_t outer = 1, inner = 1;
  for (int i = 0; i < dim; ++i) outer *= out[i];
  for (size_t i = dim + 1; i < out.size(); ++i) inner *= out[i];
  HostTensor y(out);
  int64_t col = 0;
  for (auto* x : xs) {
    int64_t w = x->shape[dim] * inner;
    for (int64_t o = 0; o < outer; ++o)
      for (int64_t c = 0; c < w; ++c) y.data[o * out[dim] * inner + col + c] = x->data[o * w + c];
    col += w;
  }
  return y;
}

HostTensor upsample_nearest(const HostTensor& x, int64_t out_h, int64_t out_w) {
  const int64_t P = x.shape[0] * x.shape[1], H = x.shape[2], W = x.shape[3];
  HostTensor y({x.shape[0], x.shape[1], out_h, out_w});
  const float sh = static_cast<float>(H) / static_cast<float>(out_h), sw = static_cast<float>(W) / static_cast<float>(out_w);
  for (int64_t p = 0; p < P; ++p)
    for (int64_t oy = 0; oy < out_h; ++oy)
      for (int64_t ox = 0; ox < out_w; ++ox) {
        int64_t sy = std::min<int64_t>(static_cast<int64_t>(std::floor(static_cast<float>(oy) * sh)), H - 1);
        int64_t sx = std::min<int64_t>(static_cast<int64_t>(std::floor(static_cast<float>(ox) * sw)), W - 1);
        y.data[(p * out_h + oy) * out_w + ox] = x.data[(p * H + sy) * W + sx];
      }
  return y;
}

}  // namespace ref
}  // namespace diffcalib::ops
