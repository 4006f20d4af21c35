// How an op records its work: resolved tensor locations, windows of them as
// shader bindings, and dispatches. Ops see nothing of Vulkan beyond this.
#pragma once
#include <array>
#include <cstdint>
#include <initializer_list>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "engine/graph/tensor.h"
#include "engine/vk/context.h"
#include "engine/vk/program.h"

namespace diffcalib {

namespace vk {
class PipelineCache;
}

struct TensorRef {
  VkBuffer buffer = VK_NULL_HANDLE;
  VkDeviceSize offset = 0;  // bytes, aligned to the allocator's alignment
  Shape shape;
  DType dtype = DType::f32;
  int64_t numel() const { return diffcalib::numel(shape); }
};

// A binding that covers elements [first, first + count) of a tensor: the view
// starts at an aligned element at or before `first`; `shift` is the difference,
// which shaders add to their indices (push constants).
struct Window {
  vk::TensorBinding binding;
  uint32_t shift = 0;
};

class Dispatcher {
 public:
  Dispatcher(vk::Context& ctx, vk::PipelineCache& pipelines, vk::Program& program)
      : ctx_(ctx), pipelines_(pipelines), program_(program) {}

  const vk::DeviceLimits& limits() const { return ctx_.limits(); }
  // True when ops should use their CPU-device kernel variants.
  bool cpu_device() const { return ctx_.cpu_kernels(); }
  // True when ops should use their cooperative-matrix variants (KernelOptions::coopmat).
  bool coopmat() const { return ctx_.kernels().coopmat; }
  // Their matrix units' shape (vk::Context::matrix_shape), and the subgroup size they
  // plan workgroups for (KernelOptions::coopmat_subgroup_size, else the device's
  // largest, so that every subgroup the driver makes is full).
  const vk::MatrixShape& matrix_shape() const { return *ctx_.matrix_shape(); }
  uint32_t coopmat_subgroup_size() const {
    const int forced = ctx_.kernels().coopmat_subgroup_size;
    return forced > 0 ? static_cast<uint32_t>(forced) : ctx_.limits().max_subgroup_size;
  }
  // 1 where kernels write their output rows in a loop (vk::Context::row_loops), as the
  // ROW_LOOP specialization constant of the kernels that take it.
  uint32_t row_loop() const { return ctx_.row_loops() ? 1u : 0u; }
  // The most elements one binding may span.
  uint64_t max_binding_elements() const { return ctx_.limits().max_texel_buffer_elements; }

  Window window(const TensorRef& t, uint64_t first, uint64_t count) const;
  Window whole(const TensorRef& t) const { return window(t, 0, static_cast<uint64_t>(t.numel())); }
  // The same window read as vec4 texels, when `first` falls on a texel boundary (shift % 4 == 0).
  std::optional<Window> window_vec4(const TensorRef& t, uint64_t first, uint64_t count) const;
  // An fp16 window read as RGBA32UI texels of 8 halves each, when `first` falls on
  // a texel boundary (shift % 8 == 0); nullopt for other dtypes.
  std::optional<Window> window_packed8(const TensorRef& t, uint64_t first, uint64_t count) const;
  // The largest number of consecutive outer slices (each `elements_per_slice` long)
  // that fit one binding wherever they start; throws when even one does not fit.
  uint64_t slices_per_binding(uint64_t elements_per_slice, const std::string& op) const;

  void dispatch(const std::string& shader, const std::vector<uint32_t>& spec, std::span<const Window> inputs,
                const Window& output, const void* push, uint32_t push_bytes, std::array<uint32_t, 3> groups,
                const std::string& label);
  template <typename Push>
  void dispatch(const std::string& shader, const std::vector<uint32_t>& spec, std::initializer_list<Window> inputs,
                const Window& output, const Push& push, std::array<uint32_t, 3> groups, const std::string& label) {
    static_assert(sizeof(Push) <= 128, "push constants are limited to 128 bytes");
    dispatch(shader, spec, std::span<const Window>(inputs.begin(), inputs.size()), output, &push,
             sizeof(Push), groups, label);
  }

  // Workgroups of `per_group` for `total` items of a grid-stride 1-D kernel (x only, capped at the device limit).
  std::array<uint32_t, 3> groups_1d(uint64_t total, uint32_t per_group) const;
  static constexpr uint64_t kCpuMaxGroups = 64;

 private:
  std::optional<Window> window_texels(const TensorRef& t, uint64_t first, uint64_t count, uint64_t per_texel) const;

  vk::Context& ctx_;
  vk::PipelineCache& pipelines_;
  vk::Program& program_;
};

inline uint32_t ceil_div(uint64_t a, uint64_t b) { return static_cast<uint32_t>((a + b - 1) / b); }

}  // namespace diffcalib
