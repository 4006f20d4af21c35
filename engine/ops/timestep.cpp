// Sinusoidal timestep embedding (shaders/timestep/timestep_embedding.comp). The timestep is
// a graph input, so a denoising loop changes it without re-recording.
#include <cmath>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

// The frequencies exactly as diffusers computes them in fp32:
// exp(-log(max_period) * arange(half) / (half - shift)).
std::vector<float> frequencies(int half, float freq_shift, float max_period) {
  std::vector<float> f(static_cast<size_t>(half));
  const float neg_log = -static_cast<float>(std::log(static_cast<double>(max_period)));
  for (int i = 0; i < half; ++i) {
    float exponent = neg_log * static_cast<float>(i);
    exponent = exponent / (static_cast<float>(half) - freq_shift);
    f[static_cast<size_t>(i)] = std::exp(exponent);
  }
  return f;
}

class TimestepNode : public Op {
 public:
  TimestepNode(int dim, bool flip) : dim_(dim), flip_(flip) {}
  std::string name() const override { return "timestep_embedding"; }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const uint32_t batch = u32(out.shape[0]);
    struct {
      uint32_t batch, half_dim, dim, flip;
    } push{batch, u32(dim_ / 2), u32(dim_), flip_ ? 1u : 0u};
    d.dispatch("timestep_embedding", {}, {d.whole(in[0]), d.whole(in[1])}, d.whole(out), push,
               d.groups_1d(static_cast<uint64_t>(batch) * dim_, 64), name());
  }

 private:
  int dim_;
  bool flip_;
};

}  // namespace

Value timestep_embedding(Value t, int dim, bool flip_sin_to_cos, float freq_shift, float max_period) {
  Graph& g = graph_of("timestep_embedding", {t});
  check(t.rank() == 1, "timestep_embedding: timesteps must be [B], got ", t.shape());
  check(dim >= 2, "timestep_embedding: dimension ", dim, " is too small");
  Value freq = g.param("timestep_embedding.freq#" + std::to_string(g.nodes().size()), {dim / 2},
                       frequencies(dim / 2, freq_shift, max_period), DType::f32);
  return add_node<TimestepNode>(g, {t, freq}, {t.dim(0), dim}, dim, flip_sin_to_cos);
}

namespace ref {

HostTensor timestep_embedding(const HostTensor& t, int dim, bool flip_sin_to_cos, float freq_shift, float max_period) {
  const int half = dim / 2;
  std::vector<float> f = frequencies(half, freq_shift, max_period);
  HostTensor y({t.shape[0], dim});
  for (int64_t b = 0; b < t.shape[0]; ++b)
    for (int i = 0; i < half; ++i) {
      float arg = t.data[b] * f[i];  // fp32 product, as torch
      double s = std::sin(static_cast<double>(arg)), c = std::cos(static_cast<double>(arg));
      y.data[b * dim + i] = static_cast<float>(flip_sin_to_cos ? c : s);
      y.data[b * dim + half + i] = static_cast<float>(flip_sin_to_cos ? s : c);
    }
  return y;
}

}  // namespace ref
}  // namespace diffcalib::ops
