// UNet2DConditionModel (diffusers 0.25) built on the graph from its config.json.
#pragma once
#include <string>
#include <vector>

#include "engine/graph/graph.h"
#include "engine/io/config.h"
#include "engine/models/weights.h"

namespace diffcalib::models {

struct UNetConfig {
  int64_t in_channels = 4, out_channels = 4;
  std::vector<std::string> down_block_types, up_block_types;
  std::string mid_block_type = "UNetMidBlock2DCrossAttn";
  std::vector<int64_t> block_out_channels;
  int layers_per_block = 2;
  std::vector<int64_t> heads;  // per down block (attention_head_dim quirk resolved)
  std::vector<int64_t> transformer_layers;  // per down block
  int64_t cross_attention_dim = 1024;
  bool use_linear_projection = false;
  bool upcast_attention = false;  // attention is always computed in fp32
  int norm_num_groups = 32;
  float norm_eps = 1e-5f;
  bool flip_sin_to_cos = true;
  float freq_shift = 0;
  int conv_in_kernel = 3, conv_out_kernel = 3;
  float mid_block_scale_factor = 1;

  static UNetConfig parse(const io::Config& c);
  int64_t time_embed_dim() const { return block_out_channels[0] * 4; }
  // The spatial factor between sample and the deepest level (2^downsamplers).
  int64_t downscale() const { return int64_t(1) << (block_out_channels.size() - 1); }
};

// sample [B, in, h, w], timesteps [B], context [B, T, cross_attention_dim] -> [B, out, h, w].
Value build_unet(Graph& g, Weights& w, const UNetConfig& c, Value sample, Value timesteps, Value context);

}  // namespace diffcalib::models
