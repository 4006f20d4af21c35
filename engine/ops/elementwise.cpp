// Elementwise ops: binary with broadcasting (shaders/elementwise/binary.comp; binary_rows_vec4.comp
// for [rows, D] outputs in whole texels), unary (shaders/elementwise/unary.comp) and GEGLU
// (shaders/elementwise/geglu.comp; geglu_vec4.comp for whole texels).
#include <algorithm>
#include <cmath>
#include <optional>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

const char* binary_name(BinaryOp op) { return op == BinaryOp::add ? "add" : op == BinaryOp::mul ? "mul" : "sub"; }
const char* unary_name(UnaryOp op) { return op == UnaryOp::silu ? "silu" : op == UnaryOp::gelu ? "gelu" : "scale"; }

Shape broadcast_shape(const char* op, const Shape& a, const Shape& b) {
  size_t r = std::max(a.size(), b.size());
  Shape out(r);
  for (size_t i = 0; i < r; ++i) {
    int64_t da = i < r - a.size() ? 1 : a[i - (r - a.size())];
    int64_t db = i < r - b.size() ? 1 : b[i - (r - b.size())];
    check(da == db || da == 1 || db == 1, op, ": shapes ", a, " and ", b, " do not broadcast");
    out[i] = std::max(da, db);
  }
  return out;
}

// Element strides of `s` broadcast to `out` (0 where broadcast).
std::vector<int64_t> broadcast_strides(const Shape& s, const Shape& out) {
  size_t r = out.size(), off = r - s.size();
  std::vector<int64_t> st(r, 0);
  int64_t acc = 1;
  for (size_t i = r; i-- > off;) {
    int64_t d = s[i - off];
    st[i] = d == 1 ? 0 : acc;
    acc *= d;
  }
  return st;
}

// The output's dims merged where neither operand's broadcasting changes, padded to 4.
struct Collapsed {
  int64_t dims[4];
  int64_t sa[4], sb[4];
};

Collapsed collapse(const Shape& out, std::vector<int64_t> sa, std::vector<int64_t> sb) {
  std::vector<int64_t> d(out.begin(), out.end());
  for (size_t i = d.size(); i-- > 1;) {
    bool merge_inner = d[i - 1] == 1 || (sa[i - 1] == sa[i] * d[i] && sb[i - 1] == sb[i] * d[i]);
    if (d[i] != 1 && !merge_inner) continue;
    if (d[i] != 1) {  // the merged dimension steps like the inner one
      d[i - 1] *= d[i];
      sa[i - 1] = sa[i];
      sb[i - 1] = sb[i];
    }
    d.erase(d.begin() + static_cast<long>(i));
    sa.erase(sa.begin() + static_cast<long>(i));
    sb.erase(sb.begin() + static_cast<long>(i));
  }
  check(d.size() <= 4, "binary op: broadcast pattern needs more than 4 dimensions");
  Collapsed c{};
  size_t pad = 4 - d.size();
  for (size_t i = 0; i < 4; ++i) {
    c.dims[i] = i < pad ? 1 : d[i - pad];
    c.sa[i] = i < pad ? 0 : sa[i - pad];
    c.sb[i] = i < pad ? 0 : sb[i - pad];
  }
  return c;
}

class BinaryNode : public Op {
 public:
  BinaryNode(BinaryOp op, float scale) : op_(op), scale_(scale) {}
  std::string name() const override { return binary_name(op_); }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    Collapsed c = collapse(out.shape, broadcast_strides(in[0].shape, out.shape),
                           broadcast_strides(in[1].shape, out.shape));
    // Split along the outermost dimension that is not 1 when a binding would be too large.
    int k = 0;
    while (k < 3 && c.dims[k] == 1) ++k;
    uint64_t inner = 1;
    for (int i = k + 1; i < 4; ++i) inner *= static_cast<uint64_t>(c.dims[i]);
    uint64_t per = d.slices_per_binding(inner, name());
    for_chunks(static_cast<uint64_t>(c.dims[k]), per, [&](uint64_t first, uint64_t count) {
      auto span_of = [&](const TensorRef& t, const int64_t* st) {
        uint64_t lo = first * st[k], hi = lo + (count - 1) * st[k] + 1;
        for (int i = k + 1; i < 4; ++i) hi += static_cast<uint64_t>((c.dims[i] - 1) * st[i]);
        return d.window(t, lo, hi - lo);
      };
      if (record_rows_vec4(d, in, out, c, k, first, count)) return;
      Window wa = span_of(in[0], c.sa), wb = span_of(in[1], c.sb);
      Window wy = d.window(out, first * inner, count * inner);
      int64_t dims[4] = {c.dims[0], c.dims[1], c.dims[2], c.dims[3]};
      dims[k] = static_cast<int64_t>(count);
      struct {
        uint32_t n, d1, d2, d3, as0, as1, as2, as3, bs0, bs1, bs2, bs3, a_off, b_off, y_off;
        float scale;
      } push{u32(count * inner), u32(dims[1]), u32(dims[2]), u32(dims[3]), u32(c.sa[0]), u32(c.sa[1]),
             u32(c.sa[2]), u32(c.sa[3]), u32(c.sb[0]), u32(c.sb[1]), u32(c.sb[2]), u32(c.sb[3]), wa.shift,
             wb.shift, wy.shift, scale_};
      d.dispatch("binary", {static_cast<uint32_t>(op_)}, {wa, wb}, wy, push, d.groups_1d(count * inner, 64), name());
    });
  }

 private:
  // shaders/elementwise/binary_rows_vec4.comp for outputs that collapse to [rows, D], D % 4 == 0,
  // where each operand is a full [rows, D] or one value a row (rows = dims[2] of this
  // chunk, D = dims[3]); false where it does not apply.
  bool record_rows_vec4(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out, const Collapsed& c, int k,
                        uint64_t first, uint64_t count) const {
    if (c.dims[0] != 1 || c.dims[1] != 1 || k != 2 || c.dims[3] % 4 != 0) return false;
    const uint64_t D = static_cast<uint64_t>(c.dims[3]);
    struct Operand {
      bool full;
      uint64_t row;
    };
    auto kind = [&](const int64_t* st) -> std::optional<Operand> {
      if (st[3] == 1 && st[2] % 4 == 0) return Operand{true, static_cast<uint64_t>(st[2])};
      if (st[3] == 0) return Operand{false, static_cast<uint64_t>(st[2])};
      return std::nullopt;
    };
    const auto ka = kind(c.sa), kb = kind(c.sb);
    if (!ka || !kb) return false;
    auto window_of = [&](const TensorRef& t, const Operand& o) {
      const uint64_t lo = first * o.row, len = (count - 1) * o.row + (o.full ? D : 1);
      return d.window_vec4(t, lo / 4 * 4, len + lo % 4);  // a per-row operand may start inside a texel
    };
    auto wa = window_of(in[0], *ka), wb = window_of(in[1], *kb);
    auto wy = d.window_vec4(out, first * D, count * D);
    if (!wa || !wb || !wy) return false;
    const uint32_t a_off = wa->shift + u32(first * ka->row % 4), b_off = wb->shift + u32(first * kb->row % 4);
    if ((ka->full && a_off % 4 != 0) || (kb->full && b_off % 4 != 0)) return false;
    struct {
      uint32_t n4, d4, a_off, a_row, b_off, b_row, y_off4;
      float scale;
    } push{u32(count * D / 4), u32(D / 4), a_off, u32(ka->row), b_off, u32(kb->row), wy->shift / 4, scale_};
    d.dispatch("binary_rows_vec4", {static_cast<uint32_t>(op_), ka->full ? 1u : 0u, kb->full ? 1u : 0u}, {*wa, *wb},
               *wy, push, d.groups_1d(count * D / 4, 64), name());
    return true;
  }

  BinaryOp op_;
  float scale_;
};

class UnaryNode : public Op {
 public:
  UnaryNode(UnaryOp op, float scale) : op_(op), scale_(scale) {}
  std::string name() const override { return unary_name(op_); }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    uint64_t per = d.slices_per_binding(1, name());
    for_chunks(static_cast<uint64_t>(out.numel()), per, [&](uint64_t first, uint64_t count) {
      Window wx = d.window(in[0], first, count), wy = d.window(out, first, count);
      struct {
        uint32_t n, x_off, y_off;
        float scale;
      } push{u32(count), wx.shift, wy.shift, scale_};
      d.dispatch("unary", {static_cast<uint32_t>(op_)}, {wx}, wy, push, d.groups_1d(count, 64), name());
    });
  }

 private:
  UnaryOp op_;
  float scale_;
};

class GegluNode : public Op {
 public:
  std::string name() const override { return "geglu"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const uint64_t dim = static_cast<uint64_t>(out.shape.back());
    uint64_t rows = static_cast<uint64_t>(out.numel()) / dim;
    uint64_t per = d.slices_per_binding(2 * dim, name());
    for_chunks(rows, per, [&](uint64_t first, uint64_t count) {
      // whole-texel rows: the vec4 kernel (why: geglu_vec4.comp)
      auto wx4 = d.window_vec4(in[0], first * 2 * dim, count * 2 * dim);
      auto wy4 = d.window_vec4(out, first * dim, count * dim);
      if (dim % 4 == 0 && wx4 && wy4) {
        struct {
          uint32_t n4, d4, x_off4, y_off4;
        } push{u32(count * dim / 4), u32(dim / 4), wx4->shift / 4, wy4->shift / 4};
        d.dispatch("geglu_vec4", {}, {*wx4}, *wy4, push, d.groups_1d(count * dim / 4, 64), name());
        return;
      }
      Window wx = d.window(in[0], first * 2 * dim, count * 2 * dim), wy = d.window(out, first * dim, count * dim);
      struct {
        uint32_t n, d, x_off, y_off;
      } push{u32(count * dim), u32(dim), wx.shift, wy.shift};
      d.dispatch("geglu", {}, {wx}, wy, push, d.groups_1d(count * dim, 64), name());
    });
  }
};

}  // namespace

Value binary(BinaryOp op, Value a, Value b, float scale) {
  Graph& g = graph_of(binary_name(op), {a, b});
  Shape out = broadcast_shape(binary_name(op), a.shape(), b.shape());
  return add_node<BinaryNode>(g, {a, b}, out, op, scale);
}

Value unary(UnaryOp op, Value x, float scale) {
  Graph& g = graph_of(unary_name(op), {x});
  return add_node<UnaryNode>(g, {x}, x.shape(), op, scale);
}

Value geglu(Value x) {
  Graph& g = graph_of("geglu", {x});
  check(x.dim(-1) % 2 == 0, "geglu: last dimension of ", x.shape(), " is odd");
  Shape out = x.shape();
  out.back() /= 2;
  return add_node<GegluNode>(g, {x}, out);
}

namespace ref {

HostTensor binary(BinaryOp op, const HostTensor& a, const HostTensor& b, float scale) {
  Shape out = broadcast_shape("ref::binary", a.shape, b.shape);
  auto sa = broadcast_strides(a.shape, out), sb = broadcast_strides(b.shape, out);
  HostTensor y(out);
  for (int64_t i = 0; i < y.numel(); ++i) {
    int64_t r = i, ia = 0, ib = 0;
    for (size_t k = out.size(); k-- > 0;) {
      int64_t idx = r % out[k];
      r /= out[k];
      ia += idx * sa[k];
      ib += idx * sb[k];
    }
    double x = a.data[ia], z = b.data[ib];
    double v = op == BinaryOp::add ? x + z : op == BinaryOp::mul ? x * z : x - z;
    y.data[i] = static_cast<float>(v * scale);
  }
  return y;
}

static double gelu_exact(double x) { return 0.5 * x * (1.0 + std::erf(x / std::sqrt(2.0))); }

HostTensor unary(UnaryOp op, const HostTensor& x, float scale) {
  HostTensor y(x.shape);
  for (int64_t i = 0; i < x.numel(); ++i) {
    double v = x.data[i];
    y.data[i] = static_cast<float>(op == UnaryOp::silu   ? v / (1.0 + std::exp(-v))
                                   : op == UnaryOp::gelu ? gelu_exact(v)
                                                         : v * scale);
  }
  return y;
}

HostTensor geglu(const HostTensor& x) {
  Shape s = x.shape;
  int64_t d = s.back() / 2;
  s.back() = d;
  HostTensor y(s);
  for (int64_t r = 0; r < y.numel() / d; ++r)
    for (int64_t c = 0; c < d; ++c)
      y.data[r * d + c] = static_cast<float>(double(x.data[r * 2 * d + c]) * gelu_exact(x.data[r * 2 * d + d + c]));
  return y;
}

}  // namespace ref
}  // namespace diffcalib::ops
