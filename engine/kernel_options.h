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
  // The cooperative-matrix variants (matrix units through VK_KHR_cooperative_matrix:
  // fp16 operands, fp32 sums) for GEMMs, 3x3 convolutions and attention. Set only
  // where the device offers a shape they take (vk::kernel_matrix_shape); never with cpu.
  bool coopmat = false;
  bool winograd = true;         // Winograd 3x3 convolutions where cpu takes them
  bool winograd2 = true;        // their F(2x2) form (winograd alone keeps F(4x4))
  bool attention_rows = true;   // fused attention with lanes over queries (cpu)
  bool storage_outputs = true;  // outputs as storage buffers where they fit, else texel buffers
  bool row_loops = false;       // kernels write output rows in a loop (ROW_LOOP in common.glsl)
  // The driver ends an invocation's loops after 65535 iterations in all (lavapipe's
  // gallivm): long loops run as chains of dispatches.
  bool loop_limit = false;
  // Queries an invocation of attention_rows takes (4, 8 or 16); 0 picks by length.
  // Never from the environment: the op tests pin each tier with it.
  int attention_queries = 0;
  // The subgroup size the cooperative-matrix kernels plan their workgroups for; 0:
  // the device's. They are right for any size the driver gives; the op tests set
  // another to check that.
  int coopmat_subgroup_size = 0;
};

// "cpu", "gpu" or "coopmat": the family `o` selects.
const char* kernel_family(const KernelOptions& o);

// `defaults` with the environment's overrides: DIFFCALIB_KERNELS=cpu|gpu|coopmat
// (unless `kind` names one), and DIFFCALIB_WINOGRAD, DIFFCALIB_WINOGRAD2,
// DIFFCALIB_ATTENTION_ROWS, DIFFCALIB_STORAGE_OUTPUTS set to 0. Throws for a `kind`
// or DIFFCALIB_KERNELS that is none of them; whether the device can run coopmat is
// the context's to check.
KernelOptions kernel_options(KernelOptions defaults, const std::string& kind = "");

}  // namespace diffcalib
