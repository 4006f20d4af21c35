// SPIR-V embedded at build time (cmake/shaders.cmake). Each shader exists in four
// variants that differ only in the binding of the tensor they write.
#pragma once
#include <cstddef>
#include <cstdint>
#include <span>
#include <string_view>

namespace diffcalib::vk {

struct EmbeddedShader {
  const char* name;     // file stem in shaders/, e.g. "gemm"
  const char* variant;  // "f32" / "f16": R32F / R16F storage texel buffer; "f32s" / "f16s": storage buffer
  const uint32_t* code;
  size_t words;
};

std::span<const EmbeddedShader> embedded_shaders();

// The shader `name` in `variant` (see EmbeddedShader), or null.
inline const EmbeddedShader* find_embedded_shader(std::string_view name, std::string_view variant) {
  for (const auto& s : embedded_shaders())
    if (name == s.name && variant == s.variant) return &s;
  return nullptr;
}

}  // namespace diffcalib::vk
