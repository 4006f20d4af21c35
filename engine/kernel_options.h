// Which kernel forms the ops choose, for one device. The device sets the defaults
// (vk::Context); the environment may override a few of them for comparisons, read
// in one place (kernel_options below). docs/environment.md has the table.
#pragma once
#include <string>

namespace diffcalib {

struct KernelOptions {
  // The CPU-device variants (texel-buffer reads, register blocking, no shared
  // memory): lavapipe's. Graphs built for them may take forms that pay only there,
  // such as Winograd convolutions. Any graph runs on any device.
  bool cpu = false;
  bool winograd = true;         // Winograd 3x3 convolutions where cpu takes them
  bool winograd2 = true;        // their F(2x2) form (winograd alone keeps F(4x4))
  bool attention_rows = true;   // fused attention with lanes over queries (cpu)
  bool storage_outputs = true;  // outputs as storage buffers where they fit, else texel buffers
  bool row_loops = false;       // kernels write output rows in a loop (ROW_LOOP in common.glsl)
  // Queries an invocation of attention_rows takes (4, 8 or 16); 0 picks by length.
  // Never from the environment: the op tests pin each tier with it.
  int attention_queries = 0;
};

// `defaults` with the environment's overrides: DIFFCALIB_KERNELS=cpu|gpu (unless
// `kind` names one), and DIFFCALIB_WINOGRAD, DIFFCALIB_WINOGRAD2,
// DIFFCALIB_ATTENTION_ROWS, DIFFCALIB_STORAGE_OUTPUTS set to 0. Throws for a `kind`
// or DIFFCALIB_KERNELS that is neither.
KernelOptions kernel_options(KernelOptions defaults, const std::string& kind = "");

}  // namespace diffcalib
