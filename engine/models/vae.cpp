// AutoencoderKL in the order diffusers runs it (autoencoder_kl.py, vae.py), with
// diffusers' weight names. Encoder and decoder are separate graphs: the pipeline
// runs the encoder once and the decoder per ensemble member.
#include "engine/models/vae.h"

#include "engine/error.h"
#include "engine/models/blocks.h"
#include "engine/ops/ops.h"

namespace diffcalib::models {

namespace {
constexpr float kEps = 1e-6f;  // the VAE's resnet and norm eps

Value mid_block(const Scope& m, Value h, const VaeConfig& c) {
  const int64_t ch = h.dim(1);
  h = resnet_block(m / "resnets" / 0, h, {}, ch, c.norm_num_groups, kEps);
  if (c.mid_block_add_attention) h = vae_attention(m / "attentions" / 0, h, c.norm_num_groups, kEps);
  return resnet_block(m / "resnets" / 1, h, {}, ch, c.norm_num_groups, kEps);
}
}  // namespace

VaeConfig VaeConfig::parse(const io::Config& c) {
  VaeConfig v;
  // Ranges before use: nothing below divides by or narrows a value that is not checked.
  constexpr int64_t kMaxChannels = 1 << 16;
  v.in_channels = c.integer_in("in_channels", 1, kMaxChannels, 3);
  v.out_channels = c.integer_in("out_channels", 1, kMaxChannels, 3);
  v.latent_channels = c.integer_in("latent_channels", 1, 1024, 4);
  auto down = c.strings("down_block_types"), up = c.strings("up_block_types");
  check(!down.empty() && down.size() <= 8 && down.size() == up.size(), c.source(),
        ": down_block_types and up_block_types must match, 1 to 8");
  for (auto& t : down) check(t == "DownEncoderBlock2D", c.source(), ": unsupported down block type '", t, "'");
  for (auto& t : up) check(t == "UpDecoderBlock2D", c.source(), ": unsupported up block type '", t, "'");
  v.block_out_channels = c.integers_in("block_out_channels", down.size(), 1, kMaxChannels);
  v.layers_per_block = static_cast<int>(c.integer_in("layers_per_block", 1, 64, 1));
  v.norm_num_groups = static_cast<int>(c.integer_in("norm_num_groups", 1, 4096, 32));
  v.scaling_factor = static_cast<float>(c.number_in("scaling_factor", 1e-6, 1e6, 0.18215));
  v.mid_block_add_attention = c.boolean("mid_block_add_attention", true);
  for (int64_t ch : v.block_out_channels)
    check(ch % v.norm_num_groups == 0, c.source(), ": 'block_out_channels' ", ch,
          " is not a multiple of 'norm_num_groups' ", v.norm_num_groups);
  return v;
}

Value build_vae_encoder(Graph& g, Weights& w, const VaeConfig& c, Value image) {
  check(image.rank() == 4 && image.dim(1) == c.in_channels, "vae: image ", image.shape(), " must be [B, ", c.in_channels,
        ", H, W]");
  const Scope e{g, w, "encoder"};
  const size_t n = c.block_out_channels.size();
  Value h = conv(e / "conv_in", image, c.block_out_channels[0], 3);
  for (size_t i = 0; i < n; ++i) {
    const Scope b = e / "down_blocks" / static_cast<int64_t>(i);
    for (int j = 0; j < c.layers_per_block; ++j)
      h = resnet_block(b / "resnets" / j, h, {}, c.block_out_channels[i], c.norm_num_groups, kEps);
    if (i + 1 < n) h = downsample(b / "downsamplers" / 0, h, 0);
  }
  h = mid_block(e / "mid_block", h, c);
  h = group_norm(e / "conv_norm_out", h, c.norm_num_groups, kEps, true);
  h = conv(e / "conv_out", h, 2 * c.latent_channels, 3);  // double_z: mean and log-variance
  // quant_conv, keeping only the rows that produce the mean (latent_dist.mean)
  const Scope q{g, w, "quant_conv"};
  const int64_t m = 2 * c.latent_channels;
  Value qw = w.get_rows(g, q.key("weight"), {m, m, 1, 1}, c.latent_channels);
  Value qb = w.get_rows(g, q.key("bias"), {m}, c.latent_channels);
  return ops::conv2d(h, qw, qb, {});
}

Value build_vae_decoder(Graph& g, Weights& w, const VaeConfig& c, Value latent) {
  check(latent.rank() == 4 && latent.dim(1) == c.latent_channels, "vae: latent ", latent.shape(), " must be [B, ",
        c.latent_channels, ", h, w]");
  Value z = conv(Scope{g, w, "post_quant_conv"}, latent, c.latent_channels, 1);
  const Scope d{g, w, "decoder"};
  const size_t n = c.block_out_channels.size();
  Value h = conv(d / "conv_in", z, c.block_out_channels.back(), 3);
  h = mid_block(d / "mid_block", h, c);
  for (size_t i = 0; i < n; ++i) {
    const Scope b = d / "up_blocks" / static_cast<int64_t>(i);
    const int64_t out = c.block_out_channels[n - 1 - i];
    for (int j = 0; j < c.layers_per_block + 1; ++j)
      h = resnet_block(b / "resnets" / j, h, {}, out, c.norm_num_groups, kEps);
    if (i + 1 < n) h = upsample(b / "upsamplers" / 0, h);
  }
  h = group_norm(d / "conv_norm_out", h, c.norm_num_groups, kEps, true);
  return conv(d / "conv_out", h, c.out_channels, 3);
}

}  // namespace diffcalib::models
