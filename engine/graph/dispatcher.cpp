#include "engine/graph/dispatcher.h"

#include "engine/error.h"
#include "engine/vk/pipeline.h"

namespace diffcalib {

Window Dispatcher::window(const TensorRef& t, uint64_t first, uint64_t count) const {
  const uint64_t esize = dtype_size(t.dtype);
  const uint64_t align_elems = limits().min_texel_offset_alignment / esize;
  check(first + count <= static_cast<uint64_t>(t.numel()), "window [", first, ", ", first + count,
        ") outside a tensor of ", t.numel(), " elements");
  uint64_t start = first / align_elems * align_elems;
  Window w;
  w.shift = static_cast<uint32_t>(first - start);
  w.binding.buffer = t.buffer;
  w.binding.offset = t.offset + start * esize;
  w.binding.elements = w.shift + count;
  w.binding.f16 = t.dtype == DType::f16;
  check(w.binding.elements <= max_binding_elements(), "a window of ", w.binding.elements,
        " elements exceeds the device's per-binding limit (", max_binding_elements(), ")");
  return w;
}

std::optional<Window> Dispatcher::window_texels(const TensorRef& t, uint64_t first, uint64_t count,
                                                uint64_t per_texel) const {
  Window w = window(t, first, count);
  if (w.shift % per_texel != 0) return std::nullopt;
  // Round the range up to whole texels; allocations are padded to 256 bytes, so this stays inside.
  uint64_t padded = (w.binding.elements + per_texel - 1) / per_texel * per_texel;
  if (t.offset + (w.binding.offset - t.offset) + padded * dtype_size(t.dtype) >
      t.offset + (static_cast<uint64_t>(t.numel()) * dtype_size(t.dtype) + 255) / 256 * 256)
    return std::nullopt;
  w.binding.elements = padded;
  return w;
}

std::optional<Window> Dispatcher::window_vec4(const TensorRef& t, uint64_t first, uint64_t count) const {
  std::optional<Window> w = window_texels(t, first, count, 4);
  if (w) w->binding.vec4 = true;
  return w;
}

std::optional<Window> Dispatcher::window_packed8(const TensorRef& t, uint64_t first, uint64_t count) const {
  if (t.dtype != DType::f16) return std::nullopt;
  std::optional<Window> w = window_texels(t, first, count, 8);
  if (w) w->binding.packed8 = true;
  return w;
}

uint64_t Dispatcher::slices_per_binding(uint64_t elements_per_slice, const std::string& op) const {
  const uint64_t slack = limits().min_texel_offset_alignment;  // worst-case shift, in elements
  uint64_t limit = max_binding_elements();
  check(elements_per_slice + slack <= limit, op, ": one slice of ", elements_per_slice,
        " elements does not fit the device's per-binding limit of ", limit, " elements");
  return (limit - slack) / elements_per_slice;
}

void Dispatcher::dispatch(const std::string& shader, const std::vector<uint32_t>& spec,
                          std::span<const Window> inputs, const Window& output, const void* push,
                          uint32_t push_bytes, std::array<uint32_t, 3> groups, const std::string& label) {
  const bool f16_out = output.binding.f16;
  check(!f16_out || limits().r16f_texel_write, shader, ": device cannot write fp16 texel buffers; use fp32 precision");
  // Outputs go to a storage buffer where the window allows one: lavapipe's
  // texel-buffer stores cost several times a buffer store. Windows past
  // maxStorageBufferRange or off its offset alignment, and fp16 outputs on devices
  // without 16-bit storage buffers, keep the storage texel buffer (the shader's
  // other variant).
  vk::TensorBinding out = output.binding;
  out.storage = ctx_.storage_outputs() && (!f16_out || limits().storage16) &&
                out.bytes() <= limits().max_storage_buffer_range && out.offset % limits().min_storage_offset_alignment == 0;
  const vk::Output kind = out.storage ? (f16_out ? vk::Output::storage_f16 : vk::Output::storage_f32)
                                      : (f16_out ? vk::Output::texel_f16 : vk::Output::texel_f32);
  const vk::Pipeline& p = pipelines_.get(shader, kind, static_cast<int>(inputs.size()),
                                         std::span<const uint32_t>(spec.data(), spec.size()));
  std::vector<vk::TensorBinding> bindings;
  for (const Window& w : inputs) bindings.push_back(w.binding);
  program_.dispatch(p, bindings, out, push, push_bytes, groups, label);
}

std::array<uint32_t, 3> Dispatcher::groups_1d(uint64_t total, uint32_t per_group) const {
  // 1-D kernels use grid-stride loops, so capping the count only lengthens the loop.
  // On CPU devices every workgroup costs tens of microseconds of scheduling, so a
  // few large loops beat many small groups (measured on lavapipe: 2.6 vs 500+ M elements/s).
  uint64_t groups = std::max<uint64_t>(1, (total + per_group - 1) / per_group);
  uint64_t cap = cpu_device() ? kCpuMaxGroups : limits().max_workgroup_count[0];
  return {static_cast<uint32_t>(std::min(groups, cap)), 1, 1};
}

}  // namespace diffcalib
