// The line protocol between a Prewarmer and its compile process
// (diffcalib-prewarm): one kernel a line, each answered by a line.
#pragma once
#include <vulkan/vulkan.h>

#include <cstdint>
#include <string>

#include "engine/vk/program.h"

namespace diffcalib::prewarm {

inline constexpr const char* kProgram = "diffcalib-prewarm";

// The stand-in buffer's layout: views start at 0 and end within kSpan + 512 bytes;
// its size is not a power of two, like every allocator block's (Allocator::add_block).
inline constexpr VkDeviceSize kSpan = 65536;
inline constexpr VkDeviceSize kBufferBytes = kSpan + 1024;

uint64_t fnv1a(uint64_t h, const void* data, size_t n);
// A view range with the bits lavapipe keys by as in `b` (Program::view): for an input,
// bits 8-15 zero or not; for an output texel view, bits 0-7.
VkDeviceSize stand_in_range(const vk::KernelBinding& b, bool input);
// A hash of every embedded shader: the compile program must hold the same SPIR-V as
// the library that starts it.
uint64_t shaders_hash();
// One kernel a line: shader, output variant, the specialization constants, then per
// binding its format and range flag.
std::string encode(const vk::KernelUse& u);
vk::KernelUse decode(const std::string& line);  // throws on a malformed line
std::string one_line(std::string s);  // newlines to spaces

}  // namespace diffcalib::prewarm
