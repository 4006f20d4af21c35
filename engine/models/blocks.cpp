#include "engine/models/blocks.h"

#include "engine/error.h"
#include "engine/ops/ops.h"

namespace diffcalib::models {

Value conv(const Scope& s, Value x, int64_t out_channels, int kernel, int stride, Value residual, float output_scale) {
  Value w = s.param("weight", {out_channels, x.dim(1), kernel, kernel});
  Value b = s.param("bias", {out_channels});
  return ops::conv2d(x, w, b, ops::Conv2dParams::same(kernel, stride), residual, output_scale);
}

Value linear(const Scope& s, Value x, int64_t out_features, bool bias, Value residual) {
  Value w = s.param("weight", {out_features, x.dim(-1)});
  return ops::linear(x, w, bias ? s.param("bias", {out_features}) : Value{}, residual);
}

Value group_norm(const Scope& s, Value x, int groups, float eps, bool then_silu) {
  const int64_t C = x.dim(1);
  return ops::group_norm(x, groups, s.param("weight", {C}), s.param("bias", {C}), eps, then_silu);
}

Value resnet_block(const Scope& s, Value x, Value temb, int64_t out_channels, int groups, float eps,
                   float output_scale_factor) {
  const int64_t in_channels = x.dim(1);
  Value h = group_norm(s / "norm1", x, groups, eps, true);
  h = conv(s / "conv1", h, out_channels, 3);
  if (temb) {
    Value t = linear(s / "time_emb_proj", ops::silu(temb), out_channels);
    h = ops::add(h, s.g.reshape(t, {t.dim(0), out_channels, 1, 1}));
  }
  h = group_norm(s / "norm2", h, groups, eps, true);
  // dropout is the identity at inference
  Value shortcut = in_channels != out_channels ? conv(s / "conv_shortcut", x, out_channels, 1) : x;
  return conv(s / "conv2", h, out_channels, 3, 1, shortcut, output_scale_factor);
}

Value downsample(const Scope& s, Value x, int padding) {
  const Scope c = s / "conv";
  const int64_t C = x.dim(1);
  Value w = c.param("weight", {C, C, 3, 3}), b = c.param("bias", {C});
  ops::Conv2dParams p{2, 2, padding, padding};
  if (padding == 0) p.pad_bottom = p.pad_right = 1;  // F.pad(x, (0, 1, 0, 1))
  return ops::conv2d(x, w, b, p);
}

Value upsample(const Scope& s, Value x, int64_t out_h, int64_t out_w) {
  Value up = out_h ? ops::upsample_nearest(x, out_h, out_w) : ops::upsample_nearest2x(x);
  return conv(s / "conv", up, x.dim(1), 3);
}

namespace {

Value attention(const Scope& s, Value x, Value context, int heads, int64_t inner, Value residual) {
  Value q = linear(s / "to_q", x, inner, false);
  Value k = linear(s / "to_k", context, inner, false);
  Value v = linear(s / "to_v", context, inner, false);
  Value a = ops::attention(q, k, v, heads);
  return linear(s / "to_out" / 0, a, x.dim(-1), true, residual);
}

}  // namespace

Value transformer_2d(const Scope& s, Value x, Value context, const TransformerConfig& c) {
  const int64_t C = x.dim(1), H = x.dim(2), W = x.dim(3), inner = c.heads * c.head_dim;
  Value h = group_norm(s / "norm", x, c.groups, 1e-6f, false);
  auto proj_weight = [&](const Scope& p, int64_t out, int64_t in) {
    // use_linear_projection=False checkpoints hold 1x1 conv weights: the same matrix
    if (c.linear_projection) return p.param("weight", {out, in});
    return s.g.reshape(p.param("weight", {out, in, 1, 1}), {out, in});
  };
  h = ops::linear_from_channels(h, proj_weight(s / "proj_in", inner, C), (s / "proj_in").param("bias", {inner}));
  for (int i = 0; i < c.layers; ++i) {
    const Scope b = s / "transformer_blocks" / i;
    auto norm = [&](const char* name, Value v) {
      return ops::layer_norm(v, (b / name).param("weight", {inner}), (b / name).param("bias", {inner}), 1e-5f);
    };
    Value n = norm("norm1", h);
    h = attention(b / "attn1", n, n, c.heads, inner, h);
    n = norm("norm2", h);
    h = attention(b / "attn2", n, context, c.heads, inner, h);
    n = norm("norm3", h);
    const Scope proj = b / "ff" / "net" / 0 / "proj";
    Value ff = ops::linear_geglu(n, proj.param("weight", {8 * inner, inner}), proj.param("bias", {8 * inner}));
    h = linear(b / "ff" / "net" / 2, ff, inner, true, h);
  }
  return ops::linear_to_channels(h, proj_weight(s / "proj_out", C, inner), (s / "proj_out").param("bias", {C}), x, H, W);
}

Value vae_attention(const Scope& s, Value x, int groups, float eps) {
  const int64_t C = x.dim(1), H = x.dim(2), W = x.dim(3);
  const bool old_names = !s.w.has(s.key("to_q.weight")) && s.w.has(s.key("query.weight"));
  const char* q_name = old_names ? "query" : "to_q";
  const char* k_name = old_names ? "key" : "to_k";
  const char* v_name = old_names ? "value" : "to_v";
  const std::string o_name = old_names ? "proj_attn" : "to_out.0";
  Value h = group_norm(s / "group_norm", x, groups, eps, false);
  auto proj = [&](const std::string& name) {
    const Scope p = s / name;
    return p.param("weight", {C, C});
  };
  auto bias = [&](const std::string& name) { return (s / name).param("bias", {C}); };
  Value q = ops::linear_from_channels(h, proj(q_name), bias(q_name));
  Value k = ops::linear_from_channels(h, proj(k_name), bias(k_name));
  Value v = ops::linear_from_channels(h, proj(v_name), bias(v_name));
  Value a = ops::attention(q, k, v, 1);
  return ops::linear_to_channels(a, proj(o_name), bias(o_name), x, H, W);
}

}  // namespace diffcalib::models
