// SPIR-V embedded at build time (cmake/shaders.cmake). Each shader exists in four
// variants that differ only in the binding of the tensor they write.
#pragma once
#include <cstddef>
#include <cstdint>
#include <span>

namespace diffcalib::vk {

struct EmbeddedShader {
  const char* name;     // file stem in shaders/, e.g. "gemm"
  const char* variant;  // "f32" / "f16": R32F / R16F storage texel buffer; "f32s" / "f16s": storage buffer
  const uint32_t* code;
  size_t words;
};

std::span<const EmbeddedShader> embedded_shaders();

}  // namespace diffcalib::vk
