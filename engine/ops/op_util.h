// Helpers shared by the op files (not part of the public op API).
#pragma once
#include <functional>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <utility>

#include "engine/error.h"
#include "engine/graph/dispatcher.h"
#include "engine/graph/graph.h"

namespace diffcalib::ops::detail {

inline Graph& graph_of(const char* op, std::initializer_list<Value> vs) {
  Graph* g = nullptr;
  for (const Value& v : vs) {
    if (!v) continue;
    check(g == nullptr || v.graph() == g, op, ": inputs come from different graphs");
    g = v.graph();
  }
  check(g != nullptr, op, ": no inputs");
  return *g;
}

template <typename O, typename... Args>
Value add_node(Graph& g, std::vector<Value> inputs, const Shape& out, Args&&... args) {
  return g.add(std::make_unique<O>(std::forward<Args>(args)...), std::move(inputs), out, g.activation_dtype());
}

inline int32_t i32(int64_t v) { return static_cast<int32_t>(v); }

// The push constants of the GEMM kernels (gemm.comp, gemm_tiled.comp, gemm_vec4.comp,
// gemm_coopmat.comp): sizes, then each operand's offset and strides.
struct GemmPush {
  int32_t M, N, K;
  int32_t a_off, a_sb, a_sm, a_sk;
  int32_t b_off, b_sb, b_sk, b_sn;
  int32_t c_off, c_sb, c_sm, c_sn;
  int32_t bias_off, r_off;
  float alpha, div;
};

// The specialization constants of shaders/gemm/gemm_coopmat.comp (and conv_coopmat),
// by constant_id, for the device's matrix units.
struct CoopmatConstants {
  uint32_t invocations = 128;              // 0: the workgroup, slots x the planned subgroup size
  uint32_t mm = 16, mn = 16, mk = 16;      // 1-3: the matrix units' shape
  uint32_t sg_m = 2, sg_n = 2;             // 4, 5: slots of a workgroup's tile
  uint32_t tm = 2, tn = 2;                 // 6, 7: fragments of a slot
  uint32_t ksteps = 2;                     // 8: MK-deep steps of one staged slice
  uint32_t bias = 0, residual = 0, geglu = 0;  // 9-11: the epilogue
  uint32_t kh = 3, kw = 3;                 // 12, 13: conv_coopmat's kernel
  int64_t tile_m() const { return int64_t{sg_m} * tm * mm; }  // rows of C a workgroup
  int64_t tile_n() const { return int64_t{sg_n} * tn * mn / (geglu ? 2 : 1); }  // columns of C
  std::vector<uint32_t> words() const {
    return {invocations, mm, mn, mk, sg_m, sg_n, tm, tn, ksteps, bias, residual, geglu, kh, kw};
  }
};
// The tiling for an M x N product (GEGLU: N columns of C from 2N of B) on d's matrix units.
CoopmatConstants coopmat_constants(const Dispatcher& d, int64_t M, int64_t N, bool geglu);
inline uint32_t u32(int64_t v) { return static_cast<uint32_t>(v); }

// Scratch memory for one op: an intermediate of `shape` and `dtype` that the op
// takes as its last input and may write (CPU devices accumulate fp16 outputs over
// slices of the reduction in an fp32 workspace). A node that records nothing
// makes it, so the planner keeps its bytes only until that op has run.
class WorkspaceNode : public Op {
 public:
  std::string name() const override { return "workspace"; }
  void record(Dispatcher&, std::span<const TensorRef>, const TensorRef&) const override {}
};
inline Value workspace(Graph& g, const Shape& shape, DType dtype) {
  return g.add(std::make_unique<WorkspaceNode>(), {}, shape, dtype);
}

// A parameter made once from parameter `w` (a weight in the layout a kernel reads):
// named after w's storage with `suffix`, found again on the next call, and
// shape-only when w is. `make` maps w's values to the new ones; it runs when the
// executor uploads the parameter (a lazy parameter), so it must own what it
// captures. Its dtype is w's unless `as` says otherwise.
inline Value derived_param(Value w, const std::string& suffix, const Shape& shape,
                           std::function<std::vector<float>(const std::vector<float>&)> make,
                           std::optional<DType> as = std::nullopt) {
  Graph& g = *w.graph();
  const int storage = g.storage_of(w.id());
  const std::string name = g.value(storage).name + suffix;
  if (int id = g.find(name); id >= 0) return Value(&g, id);
  const DType dtype = as.value_or(g.value(storage).dtype);
  if (g.value(storage).shape_only) return g.shape_only_param(name, shape, dtype);
  const Graph* owner = &g;
  return g.lazy_param(
      name, shape,
      [owner, storage, make = std::move(make)] {
        std::vector<float> made;
        owner->with_param_values(storage, [&](const std::vector<float>& v) { made = make(v); });
        return made;
      },
      dtype);
}

// Runs `body(first, count)` over [0, total) in chunks of at most `per_chunk` items.
template <typename F>
void for_chunks(uint64_t total, uint64_t per_chunk, F&& body) {
  for (uint64_t first = 0; first < total; first += per_chunk) body(first, std::min(per_chunk, total - first));
}

// Strides in elements of one operand: batch, then its two matrix axes.
struct Strides {
  int64_t b = 0, r = 0, c = 0;
};

// C(m, n) = alpha * sum_k A(m, k) B(k, n) (+ bias) (+ residual), divided by div, for
// `batch` matrices; operand x's element (batch i, row r, col c) sits at
// base + i * b + r * r_stride + c * c_stride of its tensor.
struct GemmSpec {
  int64_t batch = 1, M = 0, N = 0, K = 0;
  Strides a, bm, c;  // a(m, k), bm(k, n), c(m, n)
  int64_t a_base = 0, b_base = 0, c_base = 0;  // the residual shares C's layout
  int bias = 0;      // 0 none, 1 per n, 2 per m
  bool residual = false;
  float alpha = 1.0f;
  float div = 1.0f;  // the result is divided by this (diffusers' output_scale_factor)
  // C(m, n) = h * gelu(g) with h, g the products' columns n and N + n (B has 2N
  // columns, bias 2N entries): diffusers' GEGLU after its projection. No residual,
  // no scale.
  bool geglu = false;
};

// Records the dispatches of one GEMM (the kernel chosen for the device and layout).
void record_gemm(Dispatcher& d, const std::string& label, const GemmSpec& s, const TensorRef& A, const TensorRef& B,
                 const TensorRef* bias, const TensorRef* residual, const TensorRef& out);

Value conv1x1_as_gemm(Value x, Value weight, Value bias, Value residual, float output_scale);

// A 3x3, stride-1, padding-1 convolution as Winograd F(4x4, 3x3)
// (conv2d_winograd.cpp), where the graph is built for a CPU device and the shape
// gains from it; nullopt where the direct kernel should run.
std::optional<Value> winograd_conv3x3(Value x, Value weight, Value bias, Value residual, float output_scale);

}  // namespace diffcalib::ops::detail
