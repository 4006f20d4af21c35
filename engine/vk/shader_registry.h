// SPIR-V embedded at build time (cmake/shaders.cmake). Each shader exists in two
// variants that differ only in the storage format of the tensor they write.
#pragma once
#include <cstddef>
#include <cstdint>
#include <span>

namespace diffcalib::vk {

struct EmbeddedShader {
  const char* name;     // file stem in shaders/, e.g. "gemm"
  const char* variant;  // "f32" or "f16": format of the written tensor
  const uint32_t* code;
  size_t words;
};

std::span<const EmbeddedShader> embedded_shaders();

}  // namespace diffcalib::vk
