// The building blocks diffusers' UNet2DConditionModel and AutoencoderKL share,
// named like diffusers' modules (resnet.py, attention.py, transformer_2d.py).
#pragma once
#include <string>

#include "engine/graph/graph.h"
#include "engine/models/weights.h"

namespace diffcalib::models {

// Where a module's weights live: "down_blocks.0.resnets.1" and so on.
struct Scope {
  Graph& g;
  Weights& w;
  std::string prefix;
  Scope operator/(const std::string& name) const { return {g, w, prefix.empty() ? name : prefix + "." + name, }; }
  Scope operator/(int64_t index) const { return *this / std::to_string(index); }
  Value param(const std::string& name, const Shape& shape) const { return w.get(g, key(name), shape); }
  std::string key(const std::string& name) const { return prefix.empty() ? name : prefix + "." + name; }
};

// nn.Conv2d with bias, "same" padding for odd kernels.
Value conv(const Scope& s, Value x, int64_t out_channels, int kernel, int stride = 1, Value residual = {},
           float output_scale = 1.0f);
// nn.Linear; bias optional.
Value linear(const Scope& s, Value x, int64_t out_features, bool bias = true, Value residual = {});
// nn.GroupNorm (+ SiLU).
Value group_norm(const Scope& s, Value x, int groups, float eps, bool then_silu);

// ResnetBlock2D (resnet_time_scale_shift "default"); temb may be empty (VAE).
Value resnet_block(const Scope& s, Value x, Value temb, int64_t out_channels, int groups, float eps,
                   float output_scale_factor = 1.0f);
// Downsample2D with a conv: padding 1 (U-Net), or 0 with diffusers' (0, 1, 0, 1) pad (VAE encoder).
Value downsample(const Scope& s, Value x, int padding);
// Upsample2D with a conv: nearest x2, or to `size` when given (odd skip sizes).
Value upsample(const Scope& s, Value x, int64_t out_h = 0, int64_t out_w = 0);

struct TransformerConfig {
  int heads = 1;
  int64_t head_dim = 64;
  int layers = 1;
  int64_t cross_attention_dim = 0;
  bool linear_projection = true;
  int groups = 32;
};
// Transformer2DModel over NCHW with BasicTransformerBlocks (self attention,
// cross attention with `context`, GEGLU feed-forward), residual to the input.
Value transformer_2d(const Scope& s, Value x, Value context, const TransformerConfig& c);

// The VAE mid-block Attention (one head over all channels, group norm first,
// residual connection); accepts the deprecated query/key/value/proj_attn names.
Value vae_attention(const Scope& s, Value x, int groups, float eps);

}  // namespace diffcalib::models
