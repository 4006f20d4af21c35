// Normalisations: GroupNorm (+ fused SiLU) in shaders/norm/group_norm.comp and
// LayerNorm in shaders/norm/layer_norm.comp. Statistics are fp32 in both.
#include <cmath>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

class GroupNormNode : public Op {
 public:
  GroupNormNode(int groups, float eps, bool silu) : groups_(groups), eps_(eps), silu_(silu) {}
  std::string name() const override { return silu_ ? "group_norm_silu" : "group_norm"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const int64_t B = out.shape[0], C = out.shape[1], HW = out.numel() / (B * C);
    // (sample, group) slices are contiguous; split between slices when a binding would be too large.
    const uint64_t slice = static_cast<uint64_t>(C / groups_ * HW), slices = static_cast<uint64_t>(B * groups_);
    for_chunks(slices, d.slices_per_binding(slice, name()), [&](uint64_t first, uint64_t n) {
      Window wx = d.window(in[0], first * slice, n * slice);
      Window wy = d.window(out, first * slice, n * slice);
      Window wg = d.whole(in[1]), wb = d.whole(in[2]);
      struct {
        uint32_t C, HW, G, x_off, y_off, g_off, b_off, slice0, slices;
        float eps;
      } push{u32(C), u32(HW), u32(groups_), wx.shift, wy.shift, wg.shift, wb.shift, u32(first), u32(n), eps_};
      // One invocation per slice on CPU devices (see shaders/norm/group_norm.comp), unless
      // its three passes would pass lavapipe's 65535-iteration loop limit per
      // invocation; then the workgroup variant, whose lanes share the slice.
      const bool per_lane = d.cpu_device() && 3 * slice < 60000;
      const uint32_t wg_size = per_lane ? 8 : 256;
      const uint32_t groups = per_lane ? ceil_div(n, wg_size) : u32(n);
      check(groups <= d.limits().max_workgroup_count[0], name(), ": too many (sample, group) slices");
      d.dispatch("group_norm", {wg_size, silu_ ? 1u : 0u, per_lane ? 1u : 0u}, {wx, wg, wb}, wy, push, {groups, 1, 1},
                 name());
    });
  }

 private:
  int groups_;
  float eps_;
  bool silu_;
};

// GroupNorm in three steps over vec4 texels, for H * W % 4 == 0 (shaders/norm/group_norm_
// {stats,merge,apply}.comp): chunk statistics, their merge per slice, the affine
// output. Every step spreads a slice over many invocations, where the one-kernel
// GroupNormNode gives each slice one invocation (CPU devices) or one workgroup:
// several times faster on lavapipe at the VAE decoder's large levels.
struct GnChunks {
  uint64_t slice4 = 0;     // texels per (sample, group) slice
  uint64_t chunk4 = 0;     // texels per chunk (a slice's last chunk may be shorter)
  uint64_t per_slice = 0;  // chunks per slice
};

GnChunks gn_chunks(int64_t B, int64_t C, int64_t HW, int groups) {
  GnChunks c;
  c.slice4 = static_cast<uint64_t>(C / groups * HW / 4);
  // about 1,024 chunks in all (16 workgroups of 64 on a CPU device), 64 to 1,024 texels each
  const uint64_t total4 = static_cast<uint64_t>(B * groups) * c.slice4;
  c.chunk4 = std::min(c.slice4, std::clamp<uint64_t>((total4 + 1023) / 1024, 64, 1024));
  c.per_slice = (c.slice4 + c.chunk4 - 1) / c.chunk4;
  return c;
}

class GroupNormStatsNode : public Op {
 public:
  explicit GroupNormStatsNode(GnChunks c) : c_(c) {}
  std::string name() const override { return "group_norm_stats"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const uint64_t slice = 4 * c_.slice4, slices = static_cast<uint64_t>(out.numel()) / (2 * c_.per_slice);
    for_chunks(slices, d.slices_per_binding(slice, name()), [&](uint64_t first, uint64_t n) {
      auto wx = d.window_vec4(in[0], first * slice, n * slice);
      check(wx.has_value(), name(), ": input not texel-aligned (internal error)");
      Window ws = d.window(out, first * 2 * c_.per_slice, n * 2 * c_.per_slice);
      const uint64_t chunks = n * c_.per_slice;
      struct {
        uint32_t slice4, chunk4, per_slice, chunks, x_off4, s_off;
      } push{u32(c_.slice4), u32(c_.chunk4), u32(c_.per_slice), u32(chunks), wx->shift / 4, ws.shift};
      const bool per_lane = d.cpu_device();
      const uint32_t groups = per_lane ? ceil_div(chunks, 64) : u32(chunks);
      check(groups <= d.limits().max_workgroup_count[0], name(), ": too many chunks");
      d.dispatch("group_norm_stats", {64u, per_lane ? 1u : 0u}, {*wx}, ws, push, {groups, 1, 1}, name());
    });
  }

 private:
  GnChunks c_;
};

class GroupNormMergeNode : public Op {
 public:
  GroupNormMergeNode(GnChunks c, float eps) : c_(c), eps_(eps) {}
  std::string name() const override { return "group_norm_merge"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const uint64_t slices = static_cast<uint64_t>(out.numel()) / 2;
    Window ws = d.whole(in[0]), wr = d.whole(out);
    struct {
      uint32_t slice4, chunk4, per_slice, slices, s_off, r_off;
      float eps;
    } push{u32(c_.slice4), u32(c_.chunk4), u32(c_.per_slice), u32(slices), ws.shift, wr.shift, eps_};
    d.dispatch("group_norm_merge", {}, {ws}, wr, push, d.groups_1d(slices, 64), name());
  }

 private:
  GnChunks c_;
  float eps_;
};

class GroupNormApplyNode : public Op {
 public:
  GroupNormApplyNode(GnChunks c, int groups, bool silu) : c_(c), groups_(groups), silu_(silu) {}
  std::string name() const override { return silu_ ? "group_norm_silu" : "group_norm"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const int64_t B = out.shape[0], C = out.shape[1], HW = out.numel() / (B * C);
    const uint64_t slice = 4 * c_.slice4, slices = static_cast<uint64_t>(B * groups_);
    for_chunks(slices, d.slices_per_binding(slice, name()), [&](uint64_t first, uint64_t n) {
      auto wx = d.window_vec4(in[0], first * slice, n * slice);
      Window wr = d.window(in[1], first * 2, n * 2), wg = d.whole(in[2]), wb = d.whole(in[3]);
      auto wy = d.window_vec4(out, first * slice, n * slice);
      check(wx.has_value() && wy.has_value(), name(), ": tensors not texel-aligned (internal error)");
      const uint64_t chunks = n * c_.per_slice;
      struct {
        uint32_t slice4, chunk4, per_slice, chunks, hw4, cpg, G, slice0;
        uint32_t x_off4, r_off, g_off, b_off, y_off4;
      } push{u32(c_.slice4), u32(c_.chunk4), u32(c_.per_slice), u32(chunks), u32(HW / 4), u32(C / groups_),
             u32(groups_), u32(first), wx->shift / 4, wr.shift, wg.shift, wb.shift, wy->shift / 4};
      const bool per_lane = d.cpu_device();
      const auto groups = per_lane ? std::array<uint32_t, 3>{ceil_div(chunks, 64), 1, 1} : d.groups_1d(n * c_.slice4, 256);
      d.dispatch("group_norm_apply", {per_lane ? 64u : 256u, silu_ ? 1u : 0u, per_lane ? 1u : 0u}, {*wx, wr, wg, wb}, *wy,
                 push, groups, name());
    });
  }

 private:
  GnChunks c_;
  int groups_;
  bool silu_;
};

class LayerNormNode : public Op {
 public:
  explicit LayerNormNode(float eps) : eps_(eps) {}
  std::string name() const override { return "layer_norm"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const uint64_t C = static_cast<uint64_t>(out.shape.back()), rows = static_cast<uint64_t>(out.numel()) / C;
    for_chunks(rows, d.slices_per_binding(C, name()), [&](uint64_t first, uint64_t n) {
      // whole-texel rows: the vec4 kernel (why: layer_norm_vec4.comp)
      std::optional<Window> wx4, wy4, wg4, wb4;
      if (C % 4 == 0) {
        wx4 = d.window_vec4(in[0], first * C, n * C), wy4 = d.window_vec4(out, first * C, n * C);
        wg4 = d.window_vec4(in[1], 0, C), wb4 = d.window_vec4(in[2], 0, C);
      }
      if (wx4 && wy4 && wg4 && wb4) {
        struct {
          uint32_t rows, c4, x_off4, y_off4, g_off4, b_off4;
          float eps;
        } push{u32(n), u32(C / 4), wx4->shift / 4, wy4->shift / 4, wg4->shift / 4, wb4->shift / 4, eps_};
        d.dispatch("layer_norm_vec4", {}, {*wx4, *wg4, *wb4}, *wy4, push, d.groups_1d(n, 64), name());
        return;
      }
      Window wx = d.window(in[0], first * C, n * C), wy = d.window(out, first * C, n * C);
      Window wg = d.whole(in[1]), wb = d.whole(in[2]);
      struct {
        uint32_t rows, C, x_off, y_off, g_off, b_off;
        float eps;
      } push{u32(n), u32(C), wx.shift, wy.shift, wg.shift, wb.shift, eps_};
      d.dispatch("layer_norm", {}, {wx, wg, wb}, wy, push, d.groups_1d(n, 64), name());
    });
  }

 private:
  float eps_;
};

void check_affine(const char* op, Value p, int64_t C, const char* what) {
  check(p.rank() == 1 && p.dim(0) == C, op, ": ", what, " ", p.shape(), " does not match ", C, " channels");
}

}  // namespace

Value group_norm(Value x, int groups, Value gamma, Value beta, float eps, bool then_silu) {
  Graph& g = graph_of("group_norm", {x, gamma, beta});
  check(x.rank() >= 2, "group_norm: input ", x.shape(), " has no channel dimension");
  check(groups >= 1 && x.dim(1) % groups == 0, "group_norm: ", x.dim(1), " channels of ", x.shape(),
        " do not split into ", groups, " groups");
  check_affine("group_norm", gamma, x.dim(1), "weight");
  check_affine("group_norm", beta, x.dim(1), "bias");
  const int64_t B = x.dim(0), C = x.dim(1), HW = numel(x.shape()) / (B * C);
  if (HW % 4 != 0) return add_node<GroupNormNode>(g, {x, gamma, beta}, x.shape(), groups, eps, then_silu);
  const GnChunks c = gn_chunks(B, C, HW, groups);
  const int64_t slices = B * groups;
  Value stats = g.add(std::make_unique<GroupNormStatsNode>(c), {x}, {slices * static_cast<int64_t>(c.per_slice), 2},
                      DType::f32);
  Value mean_rstd = g.add(std::make_unique<GroupNormMergeNode>(c, eps), {stats}, {slices, 2}, DType::f32);
  return add_node<GroupNormApplyNode>(g, {x, mean_rstd, gamma, beta}, x.shape(), c, groups, then_silu);
}

Value layer_norm(Value x, Value gamma, Value beta, float eps) {
  Graph& g = graph_of("layer_norm", {x, gamma, beta});
  check_affine("layer_norm", gamma, x.dim(-1), "weight");
  check_affine("layer_norm", beta, x.dim(-1), "bias");
  return add_node<LayerNormNode>(g, {x, gamma, beta}, x.shape(), eps);
}

namespace ref {

HostTensor group_norm(const HostTensor& x, int groups, const HostTensor& gamma, const HostTensor& beta, float eps,
                      bool then_silu) {
  const int64_t B = x.shape[0], C = x.shape[1], HW = x.numel() / (B * C), cpg = C / groups;
  HostTensor y(x.shape);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t g = 0; g < groups; ++g) {
      const int64_t base = (b * C + g * cpg) * HW, n = cpg * HW;
      double mean = 0, var = 0;
      for (int64_t i = 0; i < n; ++i) mean += x.data[base + i];
      mean /= static_cast<double>(n);
      for (int64_t i = 0; i < n; ++i) var += (x.data[base + i] - mean) * (x.data[base + i] - mean);
      var /= static_cast<double>(n);
      double rstd = 1.0 / std::sqrt(var + eps);
      for (int64_t i = 0; i < n; ++i) {
        int64_t c = g * cpg + i / HW;
        double v = (x.data[base + i] - mean) * rstd * gamma.data[c] + beta.data[c];
        if (then_silu) v = v / (1.0 + std::exp(-v));
        y.data[base + i] = static_cast<float>(v);
      }
    }
  return y;
}

HostTensor layer_norm(const HostTensor& x, const HostTensor& gamma, const HostTensor& beta, float eps) {
  const int64_t C = x.shape.back(), rows = x.numel() / C;
  HostTensor y(x.shape);
  for (int64_t r = 0; r < rows; ++r) {
    double mean = 0, var = 0;
    for (int64_t c = 0; c < C; ++c) mean += x.data[r * C + c];
    mean /= static_cast<double>(C);
    for (int64_t c = 0; c < C; ++c) var += (x.data[r * C + c] - mean) * (x.data[r * C + c] - mean);
    var /= static_cast<double>(C);
    double rstd = 1.0 / std::sqrt(var + eps);
    for (int64_t c = 0; c < C; ++c)
      y.data[r * C + c] = static_cast<float>((x.data[r * C + c] - mean) * rstd * gamma.data[c] + beta.data[c]);
  }
  return y;
}

}  // namespace ref
}  // namespace diffcalib::ops
