// AutoencoderKL (diffusers 0.25): encoder + quant_conv (the mean of the latent
// distribution) and post_quant_conv + decoder, built from its config.json.
#pragma once
#include <string>
#include <vector>

#include "engine/graph/graph.h"
#include "engine/io/config.h"
#include "engine/models/weights.h"

namespace diffcalib::models {

struct VaeConfig {
  int64_t in_channels = 3, out_channels = 3, latent_channels = 4;
  std::vector<int64_t> block_out_channels;
  int layers_per_block = 1;
  int norm_num_groups = 32;
  float scaling_factor = 0.18215f;
  bool mid_block_add_attention = true;
  static VaeConfig parse(const io::Config& c);
  int64_t downscale() const { return int64_t(1) << (block_out_channels.size() - 1); }
};

// image [B, in, H, W] -> mean of the latent distribution [B, latent, H/f, W/f] (not scaled).
Value build_vae_encoder(Graph& g, Weights& w, const VaeConfig& c, Value image);
// latent [B, latent, h, w] (already divided by the scaling factor) -> [B, out, h*f, w*f].
Value build_vae_decoder(Graph& g, Weights& w, const VaeConfig& c, Value latent);

}  // namespace diffcalib::models
