// UNet2DConditionModel, in the order diffusers runs it (unet_2d_condition.py,
// unet_2d_blocks.py), with diffusers' weight names.
#include "engine/models/unet.h"

#include "engine/error.h"
#include "engine/models/blocks.h"
#include "engine/ops/ops.h"

namespace diffcalib::models {

UNetConfig UNetConfig::parse(const io::Config& c) {
  UNetConfig u;
  // Ranges before use: nothing below divides by or narrows a value that is not checked.
  constexpr int64_t kMaxChannels = 1 << 16;
  u.in_channels = c.integer_in("in_channels", 1, kMaxChannels, 4);
  u.out_channels = c.integer_in("out_channels", 1, kMaxChannels, 4);
  u.down_block_types = c.strings("down_block_types");
  u.up_block_types = c.strings("up_block_types");
  u.mid_block_type = c.string("mid_block_type", "UNetMidBlock2DCrossAttn");
  const size_t n = u.down_block_types.size();
  check(n >= 1 && n <= 8 && u.up_block_types.size() == n, c.source(),
        ": down_block_types and up_block_types must have the same length, 1 to 8");
  u.block_out_channels = c.integers_in("block_out_channels", n, 1, kMaxChannels);
  u.layers_per_block = static_cast<int>(c.integer_in("layers_per_block", 1, 64, 2));
  // diffusers' quirk: without num_attention_heads, attention_head_dim is the number of heads.
  u.heads = c.has("num_attention_heads") ? c.integers_in("num_attention_heads", n, 1, 4096)
                                         : c.integers_in("attention_head_dim", n, 1, 4096, 8);
  u.transformer_layers = c.integers_in("transformer_layers_per_block", n, 1, 64, 1);
  u.cross_attention_dim = c.integer_in("cross_attention_dim", 1, kMaxChannels, 1280);
  u.use_linear_projection = c.boolean("use_linear_projection", false);
  u.upcast_attention = c.boolean("upcast_attention", false);
  u.norm_num_groups = static_cast<int>(c.integer_in("norm_num_groups", 1, 4096, 32));
  u.norm_eps = static_cast<float>(c.number_in("norm_eps", 1e-12, 1.0, 1e-5));
  u.flip_sin_to_cos = c.boolean("flip_sin_to_cos", true);
  u.freq_shift = static_cast<float>(c.number_in("freq_shift", 0.0, 1.0, 0.0));
  u.conv_in_kernel = static_cast<int>(c.integer_in("conv_in_kernel", 1, 7, 3));
  u.conv_out_kernel = static_cast<int>(c.integer_in("conv_out_kernel", 1, 7, 3));
  check(u.conv_in_kernel % 2 == 1 && u.conv_out_kernel % 2 == 1, c.source(),
        ": conv_in_kernel and conv_out_kernel must be odd (the convolutions keep the size)");
  u.mid_block_scale_factor = static_cast<float>(c.number_in("mid_block_scale_factor", 1e-6, 1e6, 1.0));
  for (const auto& t : u.down_block_types)
    check(t == "CrossAttnDownBlock2D" || t == "DownBlock2D", c.source(), ": unsupported down block type '", t, "'");
  for (const auto& t : u.up_block_types)
    check(t == "CrossAttnUpBlock2D" || t == "UpBlock2D", c.source(), ": unsupported up block type '", t, "'");
  check(u.mid_block_type == "UNetMidBlock2DCrossAttn", c.source(), ": unsupported mid block type '", u.mid_block_type, "'");
  for (size_t i = 0; i < n; ++i) {
    check(u.block_out_channels[i] % u.norm_num_groups == 0, c.source(), ": 'block_out_channels' ",
          u.block_out_channels[i], " is not a multiple of 'norm_num_groups' ", u.norm_num_groups);
    check(u.block_out_channels[i] % u.heads[i] == 0, c.source(), ": 'block_out_channels' ", u.block_out_channels[i],
          " does not split into ", u.heads[i], " heads ('attention_head_dim' or 'num_attention_heads')");
  }
  for (const char* key : {"class_embed_type", "addition_embed_type", "encoder_hid_dim", "time_cond_proj_dim"})
    check(!c.has(key), c.source(), ": '", key, "' is not supported");
  check(c.string("resnet_time_scale_shift", "default") == "default", c.source(),
        ": only resnet_time_scale_shift 'default' is supported");
  return u;
}

namespace {

struct Context {
  Graph& g;
  Weights& w;
  const UNetConfig& c;
  Value temb, context;
  Scope scope(const std::string& name) const { return Scope{g, w, name}; }
};

TransformerConfig transformer_config(const UNetConfig& c, int64_t channels, int64_t heads, int64_t layers) {
  return {static_cast<int>(heads), channels / heads, static_cast<int>(layers), c.cross_attention_dim,
          c.use_linear_projection, c.norm_num_groups};
}

}  // namespace

Value build_unet(Graph& g, Weights& w, const UNetConfig& c, Value sample, Value timesteps, Value context) {
  check(sample.rank() == 4 && sample.dim(1) == c.in_channels, "unet: sample ", sample.shape(), " must be [B, ",
        c.in_channels, ", h, w]");
  check(timesteps.rank() == 1 && timesteps.dim(0) == sample.dim(0), "unet: timesteps ", timesteps.shape(),
        " must be [", sample.dim(0), "]");
  // one context for every sample ([1, T, C]: each cross attention projects it once)
  check(context.rank() == 3 && (context.dim(0) == sample.dim(0) || context.dim(0) == 1) &&
            context.dim(2) == c.cross_attention_dim,
        "unet: encoder_hidden_states ", context.shape(), " must be [", sample.dim(0), " or 1, T, ",
        c.cross_attention_dim, "]");
  const size_t n = c.block_out_channels.size();
  Context k{g, w, c, {}, context};
  const int groups = c.norm_num_groups;
  const float eps = c.norm_eps;

  // time_proj + time_embedding
  Value t = ops::timestep_embedding(timesteps, static_cast<int>(c.block_out_channels[0]), c.flip_sin_to_cos, c.freq_shift);
  t = linear(k.scope("time_embedding.linear_1"), t, c.time_embed_dim());
  k.temb = linear(k.scope("time_embedding.linear_2"), ops::silu(t), c.time_embed_dim());

  // When the sample is not a multiple of the downscale factor, each upsampler
  // resizes to the size of the skip it will be concatenated with.
  const bool forward_upsample_size = sample.dim(2) % c.downscale() != 0 || sample.dim(3) % c.downscale() != 0;

  Value h = conv(k.scope("conv_in"), sample, c.block_out_channels[0], c.conv_in_kernel);
  std::vector<Value> skips{h};

  // down_blocks
  for (size_t i = 0; i < n; ++i) {
    const Scope b = k.scope("down_blocks." + std::to_string(i));
    const int64_t out = c.block_out_channels[i];
    const bool attn = c.down_block_types[i] == "CrossAttnDownBlock2D";
    for (int j = 0; j < c.layers_per_block; ++j) {
      h = resnet_block(b / "resnets" / j, h, k.temb, out, groups, eps);
      if (attn)
        h = transformer_2d(b / "attentions" / j, h, context, transformer_config(c, out, c.heads[i], c.transformer_layers[i]));
      skips.push_back(h);
    }
    if (i + 1 < n) {
      h = downsample(b / "downsamplers" / 0, h, 1);
      skips.push_back(h);
    }
  }

  // mid_block
  {
    const Scope m = k.scope("mid_block");
    const int64_t ch = c.block_out_channels.back();
    h = resnet_block(m / "resnets" / 0, h, k.temb, ch, groups, eps, c.mid_block_scale_factor);
    h = transformer_2d(m / "attentions" / 0, h, context, transformer_config(c, ch, c.heads.back(), c.transformer_layers.back()));
    h = resnet_block(m / "resnets" / 1, h, k.temb, ch, groups, eps, c.mid_block_scale_factor);
  }

  // up_blocks: channels, heads and layers in reverse
  for (size_t i = 0; i < n; ++i) {
    const Scope b = k.scope("up_blocks." + std::to_string(i));
    const size_t level = n - 1 - i;
    const int64_t out = c.block_out_channels[level];
    const bool attn = c.up_block_types[i] == "CrossAttnUpBlock2D";
    for (int j = 0; j < c.layers_per_block + 1; ++j) {
      Value skip = skips.back();
      skips.pop_back();
      h = ops::concat({h, skip}, 1);
      h = resnet_block(b / "resnets" / j, h, k.temb, out, groups, eps);
      if (attn)
        h = transformer_2d(b / "attentions" / j, h, context,
                           transformer_config(c, out, c.heads[level], c.transformer_layers[level]));
    }
    if (i + 1 < n) {
      int64_t oh = 0, ow = 0;
      if (forward_upsample_size) oh = skips.back().dim(2), ow = skips.back().dim(3);
      h = upsample(b / "upsamplers" / 0, h, oh, ow);
    }
  }
  check(skips.empty(), "unet: internal error, skip connections left over");

  h = group_norm(k.scope("conv_norm_out"), h, groups, eps, true);
  h = conv(k.scope("conv_out"), h, c.out_channels, c.conv_out_kernel);
  return h;
}

}  // namespace diffcalib::models
