// How one DiffCalib run fits a device-memory budget. Each stage (VAE encode, the
// U-Net over a batch of members, VAE decode of one member) runs on its own
// executor; when two do not fit side by side the pipeline frees the others first.
// A stage that does not fit alone is shrunk: the U-Net runs the ensemble in
// smaller batches (same result), the VAE decodes in overlapping tiles blended
// together (close to, not bit-equal with, the untiled result: the decoder's group
// norms and attention see one tile). The decoder is tiled too where one of its
// activations would exceed the device's per-binding limit (lavapipe: 2^27 elements;
// SD's VAE at 768x768 holds 256 x 768 x 768). Only when the smallest plan does not
// fit is it an error. On CPU devices, graphs take Winograd convolutions, whose
// weights are larger (up to 4x, and always fp32: 8x in fp16 graphs); where a stage
// does not fit with them, the plan turns them off for every stage and tries again.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "engine/graph/planner.h"
#include "engine/graph/tensor.h"
#include "engine/kernel_options.h"
#include "engine/models/unet.h"
#include "engine/models/vae.h"

namespace diffcalib::diffusion {

struct RunPlan {
  int64_t unet_batch = 0;            // members per U-Net call
  int64_t tile_h = 0, tile_w = 0;    // decoder tile in latent pixels (the whole latent when untiled)
  int64_t overlap = 0;               // latent pixels neighbouring tiles share
  GraphMemory unet, encoder, decoder;  // one executor of each at the planned sizes
  uint64_t budget = 0;               // 0: unlimited
  bool winograd = true;              // KernelOptions::winograd of every stage's graph
  bool decode_tiled(int64_t h, int64_t w) const { return tile_h < h || tile_w < w; }
  // The most any stage needs, and all three side by side.
  uint64_t largest_stage() const;
  uint64_t all_stages() const { return unet.total() + encoder.total() + decoder.total(); }
  std::string describe(int64_t ensemble, int64_t h, int64_t w) const;
};

struct PlanRequest {
  int64_t height = 0, width = 0;   // processing size
  int64_t ensemble = 1;
  int64_t max_batch = 0;           // 0: as many members per U-Net call as fit
  int64_t context_tokens = 2;      // empty-text embedding length
  uint64_t budget = 0;             // device bytes (0: unlimited)
  // the most elements one of the decoder's activations may hold (0: unlimited): the
  // device's per-binding limit, which its convolutions need a whole sample within
  uint64_t max_activation_elements = 0;
  KernelOptions kernels;           // the device's (vk::Context::kernels): Graph::set_kernels
};

// One stage's executor measured from a shape-only graph (no weights needed), built
// as the pipeline builds it, and the parameters that graph reads.
struct StageMemory {
  GraphMemory memory;
  uint64_t parameters = 0;
};
StageMemory unet_memory(const models::UNetConfig& c, DType dt, int64_t batch, int64_t h, int64_t w, int64_t tokens,
                        const KernelOptions& kernels);
StageMemory encoder_memory(const models::VaeConfig& c, DType dt, int64_t H, int64_t W, const KernelOptions& kernels);
StageMemory decoder_memory(const models::VaeConfig& c, DType dt, int64_t h, int64_t w, const KernelOptions& kernels);

// Where tiles of `tile` with `overlap` start to cover `size`, as the tiled decode
// places them (Pipeline::decode) and the plan counts them: at steps of tile -
// overlap, the last flush with the end.
std::vector<int64_t> tile_starts(int64_t size, int64_t tile, int64_t overlap);

// PlanRequest::max_activation_elements for a device: what the ops' own checks allow
// one binding, less the worst-case window shift.
inline uint64_t activation_limit(uint64_t max_texel_buffer_elements, uint64_t min_texel_offset_alignment) {
  return max_texel_buffer_elements - 64 - min_texel_offset_alignment;
}

// Sizes every stage with shape-only graphs (no weights needed).
RunPlan plan_run(const models::UNetConfig& unet, const models::VaeConfig& vae, DType precision, const PlanRequest& r);

// Room an executor needs beyond its graph's bytes (alignment, allocator blocks).
inline uint64_t with_headroom(uint64_t bytes) { return bytes + bytes / 16 + (4ull << 20); }

}  // namespace diffcalib::diffusion
