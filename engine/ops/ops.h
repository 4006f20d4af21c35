// The op set every model is written against. Each function checks its
// arguments' shapes and dtypes (throwing diffcalib::Error naming the op and the
// shapes), adds one node to the inputs' graph and returns its output value.
// Outputs take the graph's activation dtype. Each family's file in this folder
// holds the functions, the recording of their shaders (shaders/<op>/<name>.comp) and
// a CPU reference (double accumulation) in namespace ref, used by the tests.
#pragma once
#include <optional>
#include <vector>

#include "engine/graph/graph.h"
#include "engine/graph/tensor.h"

namespace diffcalib::ops {

// ---- elementwise.cpp ---------------------------------------------------------
enum class BinaryOp { add, mul, sub };
enum class UnaryOp { scale, silu, gelu };
// (a OP b) * scale with numpy broadcasting.
Value binary(BinaryOp op, Value a, Value b, float scale = 1.0f);
inline Value add(Value a, Value b) { return binary(BinaryOp::add, a, b); }
inline Value mul(Value a, Value b) { return binary(BinaryOp::mul, a, b); }
inline Value sub(Value a, Value b) { return binary(BinaryOp::sub, a, b); }
Value unary(UnaryOp op, Value x, float scale = 1.0f);
inline Value silu(Value x) { return unary(UnaryOp::silu, x); }
inline Value gelu(Value x) { return unary(UnaryOp::gelu, x); }
inline Value scale(Value x, float s) { return unary(UnaryOp::scale, x, s); }
// diffusers GEGLU after its projection: [..., 2D] -> [..., D] = x[..., :D] * gelu(x[..., D:]).
Value geglu(Value x);

// ---- gemm.cpp ----------------------------------------------------------------
// Linear layer y = x W^T + b (+ residual): x [..., K], W [N, K], b [N] -> [..., N].
Value linear(Value x, Value weight, Value bias = {}, Value residual = {});
// geglu(linear(x, weight, bias)) (weight [2N, K], bias [2N] -> [..., N]) as one GEMM
// whose epilogue applies the GEGLU: the [..., 2N] projection is never stored.
Value linear_geglu(Value x, Value weight, Value bias = {});
// The same over channels of an NCHW tensor: x [B, K, H, W] -> [B, H*W, N]
// (diffusers' permute + reshape + proj_in, without a copy).
Value linear_from_channels(Value x, Value weight, Value bias = {});
// Tokens back to NCHW: x [B, H*W, K] -> [B, N, H, W] (+ residual [B, N, H, W]).
Value linear_to_channels(Value x, Value weight, Value bias, Value residual, int64_t height, int64_t width);
// Batched matrix product: a [B, M, K], b [B, K, N] -> alpha * a b  [B, M, N].
Value matmul(Value a, Value b, float alpha = 1.0f);

// ---- conv2d.cpp --------------------------------------------------------------
struct Conv2dParams {
  int stride_h = 1, stride_w = 1;
  int pad_h = 0, pad_w = 0;           // top and left
  int pad_bottom = -1, pad_right = -1;  // -1: as top / left (diffusers' VAE pads (0, 1, 0, 1))
  int bottom() const { return pad_bottom < 0 ? pad_h : pad_bottom; }
  int right() const { return pad_right < 0 ? pad_w : pad_right; }
  static Conv2dParams same(int kernel, int stride = 1) {
    return {stride, stride, kernel / 2, kernel / 2};
  }
};
// x [B, Ci, H, W], w [Co, Ci, KH, KW], bias [Co] or none -> [B, Co, OH, OW];
// then (out + residual) / output_scale when a residual is given (diffusers' resnet tail).
Value conv2d(Value x, Value weight, Value bias, const Conv2dParams& p, Value residual = {},
             float output_scale = 1.0f);

// ---- norm.cpp ----------------------------------------------------------------
// GroupNorm over [B, C, ...] with affine gamma/beta [C]; SiLU after it when `then_silu`.
Value group_norm(Value x, int groups, Value gamma, Value beta, float eps, bool then_silu = false);
// LayerNorm over the last dimension with gamma/beta [C].
Value layer_norm(Value x, Value gamma, Value beta, float eps);

// ---- attention.cpp -----------------------------------------------------------
// softmax(q k^T * scale) v per head; q [B, Nq, H*D], k/v [B, Nk, H*D] -> [B, Nq, H*D];
// k/v [1, Nk, H*D]: one k and v for every sample (cross attention on one context).
// scale defaults to 1/sqrt(D). Self attention (whole-texel rows, 32+ keys) runs as
// GEMMs over chunks of (samples, queries) whose fp32 scores stay within
// max_score_elements (0: 2^24, 64 MiB); other shapes run as one fused kernel.
Value attention(Value q, Value k, Value v, int heads, std::optional<float> scale = std::nullopt,
                int64_t max_score_elements = 0);
// Keys one attention dispatch handles at this head size; longer key ranges run as
// a chain of dispatches carrying the online-softmax state (lavapipe's loop limit).
int64_t attention_keys_per_dispatch(int64_t head_dim);

// ---- layout.cpp --------------------------------------------------------------
Value concat(const std::vector<Value>& xs, int dim);
// Nearest resize of [B, C, H, W] to [B, C, out_h, out_w] (torch "nearest").
Value upsample_nearest(Value x, int64_t out_h, int64_t out_w);
inline Value upsample_nearest2x(Value x) { return upsample_nearest(x, 2 * x.dim(2), 2 * x.dim(3)); }

// ---- timestep.cpp ------------------------------------------------------------
// diffusers get_timestep_embedding: t [B] -> [B, dim].
Value timestep_embedding(Value t, int dim, bool flip_sin_to_cos, float freq_shift, float max_period = 10000.0f);

namespace ref {
HostTensor binary(BinaryOp op, const HostTensor& a, const HostTensor& b, float scale = 1.0f);
HostTensor unary(UnaryOp op, const HostTensor& x, float scale = 1.0f);
HostTensor geglu(const HostTensor& x);
HostTensor linear(const HostTensor& x, const HostTensor& w, const HostTensor* bias, const HostTensor* residual);
HostTensor matmul(const HostTensor& a, const HostTensor& b, float alpha = 1.0f);
HostTensor conv2d(const HostTensor& x, const HostTensor& w, const HostTensor* bias, const Conv2dParams& p,
                  const HostTensor* residual = nullptr, float output_scale = 1.0f);
HostTensor group_norm(const HostTensor& x, int groups, const HostTensor& gamma, const HostTensor& beta, float eps,
                      bool then_silu);
HostTensor layer_norm(const HostTensor& x, const HostTensor& gamma, const HostTensor& beta, float eps);
HostTensor attention(const HostTensor& q, const HostTensor& k, const HostTensor& v, int heads,
                     std::optional<float> scale = std::nullopt);
HostTensor concat(const std::vector<const HostTensor*>& xs, int dim);
HostTensor upsample_nearest(const HostTensor& x, int64_t out_h, int64_t out_w);
HostTensor timestep_embedding(const HostTensor& t, int dim, bool flip_sin_to_cos, float freq_shift,
                              float max_period = 10000.0f);
// NCHW <-> tokens permutes used by tests of the channel-wise linear layers.
HostTensor channels_to_tokens(const HostTensor& x);  // [B, C, H, W] -> [B, HW, C]
HostTensor tokens_to_channels(const HostTensor& x, int64_t h, int64_t w);
}  // namespace ref

}  // namespace diffcalib::ops
