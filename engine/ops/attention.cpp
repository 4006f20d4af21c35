// Multi-head attention, fused (shaders/attention.comp): QK^T, online softmax and
// the product with V in one kernel; the scores are never stored.
#include <algorithm>
#include <cmath>

#include "engine/ops/op_util.h"
#include "engine/ops/ops.h"

namespace diffcalib::ops {

using namespace detail;

namespace {

class AttentionNode : public Op {
 public:
  AttentionNode(int heads, float scale) : heads_(heads), scale_(scale) {}
  std::string name() const override { return "attention"; }
  double flops(std::span<const TensorRef> in, const TensorRef& out) const override {
    // two products of Nq x Nk x (H*D) per sample
    return 4.0 * static_cast<double>(out.numel()) * static_cast<double>(in[1].shape[1]);
  }
  void record(Dispatcher& d, std::span<const TensorRef> in, const TensorRef& out) const override {
    const TensorRef &q = in[0], &k = in[1], &v = in[2];
    const int64_t B = q.shape[0], Nq = q.shape[1], Nk = k.shape[1], HD = q.shape[2], D = HD / heads_;
    const uint64_t q_per = static_cast<uint64_t>(Nq * HD), k_per = static_cast<uint64_t>(Nk * HD);
    uint64_t per = d.slices_per_binding(std::max(q_per, k_per), name());
    for_chunks(static_cast<uint64_t>(B), per, [&](uint64_t first, uint64_t n) {
      Window wq = d.window(q, first * q_per, n * q_per), wk = d.window(k, first * k_per, n * k_per);
      Window wv = d.window(v, first * k_per, n * k_per), wo = d.window(out, first * q_per, n * q_per);
      struct {
        int32_t Nq, Nk, H;
        int32_t q_off, q_sb, q_sn, k_off, k_sb, k_sn, v_off, v_sb, v_sn, o_off, o_sb, o_sn;
        float scale;
      } push{i32(Nq), i32(Nk), heads_, i32(wq.shift), i32(q_per), i32(HD), i32(wk.shift), i32(k_per), i32(HD),
             i32(wv.shift), i32(k_per), i32(HD), i32(wo.shift), i32(q_per), i32(HD), scale_};
      // keys per online-softmax block: 16, or all of them when fewer (cross attention on 2 tokens)
      const uint32_t kb = static_cast<uint32_t>(std::min<int64_t>(16, Nk));
      d.dispatch("attention", {static_cast<uint32_t>(D), kb}, {wq, wk, wv}, wo, push,
                 {ceil_div(Nq, 64), static_cast<uint32_t>(heads_), static_cast<uint32_t>(n)}, name());
    });
  }

 private:
  int heads_;
  float scale_;
};

}  // namespace

Value attention(Value q, Value k, Value v, int heads, std::optional<float> scale) {
  Graph& g = graph_of("attention", {q, k, v});
  check(q.rank() == 3 && k.rank() == 3 && v.rank() == 3, "attention: q ", q.shape(), ", k ", k.shape(), ", v ",
        v.shape(), " must be [B, N, heads*D]");
  check(k.shape() == v.shape(), "attention: k ", k.shape(), " and v ", v.shape(), " differ");
  check(q.dim(0) == k.dim(0) && q.dim(2) == k.dim(2), "attention: q ", q.shape(), " and k ", k.shape(),
        " disagree in batch or width");
  check(heads >= 1 && q.dim(2) % heads == 0, "attention: width ", q.dim(2), " does not split into ", heads, " heads");
  const int64_t D = q.dim(2) / heads;
  check(D <= 512, "attention: head dimension ", D, " exceeds 512");
  float s = scale ? *scale : static_cast<float>(1.0 / std::sqrt(static_cast<double>(D)));
  return add_node<AttentionNode>(g, {q, k, v}, q.shape(), heads, s);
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
        double mx = -1e300, sum = 0;
        for (int64_t j = 0; j < Nk; ++j) {
          double d = 0;
          for (int64_t c = 0; c < D; ++c) d += double(q.data[(b * Nq + i) * HD + h * D + c]) * k.data[(b * Nk + j) * HD + h * D + c];
          w[j] = d * s;
          mx = std::max(mx, w[j]);
        }
        for (int64_t j = 0; j < Nk; ++j) sum += (w[j] = std::exp(w[j] - mx));
        for (int64_t c = 0; c < D; ++c) {
          double acc = 0;
          for (int64_t j = 0; j < Nk; ++j) acc += w[j] * v.data[(b * Nk + j) * HD + h * D + c];
          o.data[(b * Nq + i) * HD + h * D + c] = static_cast<float>(acc / sum);
        }
      }
  return o;
}

}  // namespace ref
}  // namespace diffcalib::ops
