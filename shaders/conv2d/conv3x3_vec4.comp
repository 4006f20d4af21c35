#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Kernels conv3x3_vec4, conv3x3_vec4_o4 (VEC4_OUT 1: Y written as vec4 texels, TN / 4
// stores a tile row and channel), conv3x3_h8 and conv3x3_h8_o4 (H8 1: fp16 weights
// packed 8 halves to a texel); shaders/variants.cmake.
// 3x3 convolution, stride S = 1 (padding 1) or 2 (padding 1, or diffusers' VAE
// padding 0 top/left and 1 bottom/right), for input and output rows that are whole
// vec4 texels. Each invocation computes a tile of ROWS output rows x TN pixels (TN =
// 8 or 4, W_out % TN == 0) x 4 * CO4 output channels. Per input channel it fetches
// each input row the tile touches as S * TN / 4 + 2 vec4 texels (one either side)
// and reuses them for the 3 kernel columns and every output row they feed; the
// weights come blocked as [Cp / (4 * bw4), Ci * 9, 4 * bw4] (conv2d.cpp; Cp: Co rounded
// up to eights, the extra channels zero and never stored), so 4
// output channels of one tap are one vec4 fetch and the weights an invocation
// reads are one contiguous run. S = 1, TN = 8, CO4 = 2, per input channel:
// ROWS = 1, 30 fetches feed 576 FMAs; ROWS = 4, 42 fetches feed 2304 (conv2d.cpp
// says where each is used).
// With H8 1 (kernels conv3x3_h8, conv3x3_h8_o4) the weights are fp16 read 8
// halves to an RGBA32UI texel (Dispatcher::window_packed8): one fetch brings 8
// output channels of a tap, half the weight fetches (CO4 is then even and the
// weight offsets count packed texels).
#include "common.glsl"
#ifndef H8
#define H8 0
#endif
#ifndef VEC4_OUT
#define VEC4_OUT 0
#endif
// The bias and the residual (or the partial sums of earlier channel slices) are push
// constants, p.bias_on and p.residual_on, not specialization constants: lavapipe
// compiles this unrolled body for every pipeline at its first dispatch, a second or
// more each. Where one is off its binding holds some other tensor of the same format
// (the residual's: x, as vec4 texels with R4) and the uniform branch skips it.
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const int TN = 8;   // pixels per row of a tile: 8 or 4
layout(constant_id = 3) const int ROWS = 1; // output rows per tile
layout(constant_id = 4) const int CO4 = 2;  // output channels per invocation, in fours
layout(constant_id = 5) const int S = 1;    // stride, both axes: 1 or 2
layout(constant_id = 6) const int PAD = 1;  // top and left padding: 1, or 0 (S = 2)
layout(constant_id = 7) const int PIXEL_MAJOR = 0;  // CPU devices: 1, the sums' order below
layout(constant_id = 8) const int R4 = 0;   // VEC4_OUT only: 1, R bound as vec4 texels
layout(constant_id = 9) const int ROW_LOOP = 0;  // 1: the tile's output rows in a loop (common.glsl)
INPUT(0, X4);
#if H8
layout(set = 0, binding = 1) uniform utextureBuffer W4;
// out[c] = the 4 output channels c of a tap, called for c = 0 .. CO4 - 1 (c a
// constant): an even c fetches packed texel i, 8 channels, and fills out[c] and
// out[c + 1]; an odd c was filled by the call before.
#define FETCH_W(out, i, c)                                                        \
  if (c % 2 == 0) {                                                               \
    uvec4 h_ = texelFetch(W4, i);                                                 \
    out[c] = vec4(unpackHalf2x16(h_.x), unpackHalf2x16(h_.y));                    \
    out[c + 1] = vec4(unpackHalf2x16(h_.z), unpackHalf2x16(h_.w));                \
  }
#define WT 2  // vec4s per texel of the weights
#else
INPUT(1, W4);
#define FETCH_W(out, i, c) out[c] = texelFetch(W4, i)
#define WT 1
#endif
INPUT(2, BIASV);
INPUT(3, R);
#if VEC4_OUT
OUTPUT4(4, Y);  // y_off, y_sb in elements, multiples of 4 (as every Ho * Wo here)
#else
OUTPUT(4, Y);
#endif
layout(push_constant) uniform P {
  int Ci, H, Wd, Co;  // H, Wd: the input's
  int x_off4, x_sb4, w_off4, w_blk4;  // in texels; w_blk4: one block of the weights
  int bias_off, r_off, y_off, y_sb;
  float div;
  int samples;
  int Ho, Wo;
  int bias_on, residual_on;  // 1: add the bias / R
  int bw4;  // texels across a block of the weights (CO4 <= bw4)
} p;

const int MID = S * TN / 4;  // input texels under a tile row

// Fills DST, a float[4 * MID + 8], with input row IY of the channel whose plane
// starts at texel xbase, around the tile: one texel left of it, MID under it, one
// right of it (DST[4] is the tile's first input column); zeros outside the image.
#define INPUT_ROW(DST, IY)                                                                                         \
  {                                                                                                                \
    const bool row_ok_ = (IY) >= 0 && (IY) < p.H;                                                                  \
    const int t_ = xbase + (row_ok_ ? (IY) : 0) * row4;                                                            \
    vec4 tx_[MID + 2];                                                                                             \
    tx_[0] = texelFetch(X4, has_left ? t_ - 1 : t_);                                                               \
    [[unroll]] for (int q_ = 0; q_ < MID; ++q_) tx_[q_ + 1] = texelFetch(X4, t_ + q_);                             \
    tx_[MID + 1] = texelFetch(X4, has_right ? t_ + MID : t_);                                                      \
    if (!has_left) tx_[0] = vec4(0.0);                                                                             \
    if (!has_right) tx_[MID + 1] = vec4(0.0);                                                                      \
    [[unroll]] for (int q_ = 0; q_ < MID + 2; ++q_) {                                                              \
      const vec4 v_ = row_ok_ ? tx_[q_] : vec4(0.0);                                                               \
      DST[4 * q_] = v_.x, DST[4 * q_ + 1] = v_.y, DST[4 * q_ + 2] = v_.z, DST[4 * q_ + 3] = v_.w;                  \
    }                                                                                                              \
  }

// The epilogue, one output row of the tile at a time: sums holds acc, read with a
// constant row where the rows are unrolled (the copy then costs nothing) and a varying
// one in the row loop that ROW_LOOP picks (common.glsl). bias_c: the invocation's biases.
vec4 sums[ROWS][TN][CO4];
float bias_c[4 * CO4];

void store_row(int r, int co0, int oy0, int ox0, int b) {
  const int npix = p.Ho * p.Wo;
  const int oy = oy0 + r;
  if (oy >= p.Ho) return;
  [[unroll]] for (int c = 0; c < 4 * CO4; ++c) {
    const int co = co0 + c;
    if (co >= p.Co) break;  // the padding channels of a Co that is not a multiple of 4 * CO4
#if VEC4_OUT
    [[unroll]] for (int q = 0; q < TN / 4; ++q) {
      const int o = b * p.y_sb + co * npix + oy * p.Wo + ox0 + 4 * q;
      vec4 v = vec4(sums[r][4 * q][c >> 2][c & 3], sums[r][4 * q + 1][c >> 2][c & 3], sums[r][4 * q + 2][c >> 2][c & 3],
                    sums[r][4 * q + 3][c >> 2][c & 3]) + bias_c[c];
      // (lavapipe runs this under a mask even where no lane takes it: one fetch, not four)
      if (p.residual_on == 1 && R4 == 1) v = texelFetch(R, (p.r_off + o) >> 2) + v;
      if (p.residual_on == 1 && R4 == 0)
        v = vec4(LOAD(R, p.r_off + o), LOAD(R, p.r_off + o + 1), LOAD(R, p.r_off + o + 2), LOAD(R, p.r_off + o + 3)) + v;
      STORE4(Y, (p.y_off + o) >> 2, v / p.div);
    }
#else
    [[unroll]] for (int j = 0; j < TN; ++j) {
      const int o = b * p.y_sb + co * npix + oy * p.Wo + ox0 + j;
      float v = sums[r][j][c >> 2][c & 3] + bias_c[c];
      if (p.residual_on == 1) v = LOAD(R, p.r_off + o) + v;
      STORE(Y, p.y_off + o, v / p.div);
    }
#endif
  }
}

void main() {
  // x runs over the tiles of every sample, so the lanes that share a weight fetch
  // (the same output channels) can be tiles of different samples in small images
  const int tiles_per_row = p.Wo / TN, tiles = (p.Ho + ROWS - 1) / ROWS * tiles_per_row;
  const int gtile = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int co0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * 4 * CO4;
  const int b = gtile / tiles, tile = gtile % tiles;
  const int oy0 = (tile / tiles_per_row) * ROWS, ox0 = (tile % tiles_per_row) * TN;
  if (b >= p.samples || co0 >= p.Co) return;
  const int ix0 = S * ox0;  // the input column under the tile's first pixel
  const bool has_left = ix0 > 0, has_right = ix0 + S * TN < p.Wd;
  const int row4 = p.Wd >> 2, plane4 = p.H * row4;

  vec4 acc[ROWS][TN][CO4];
  [[unroll]] for (int r = 0; r < ROWS; ++r)
    [[unroll]] for (int j = 0; j < TN; ++j)
      [[unroll]] for (int c = 0; c < CO4; ++c) acc[r][j][c] = vec4(0.0);

  int xbase = p.x_off4 + b * p.x_sb4 + (ix0 >> 2);
  // in texels of the weights: a block is bw4 / WT of them a tap
  const int wbase = p.w_off4 + co0 / (4 * p.bw4) * p.w_blk4 + (co0 >> 2) % p.bw4 / WT;
  if (PIXEL_MAJOR == 1) {
    // Per input channel: its input rows and 9 taps, then one output pixel at a time,
    // its 4 * CO4 sums in registers over the taps. Lavapipe keeps the tile's sums on
    // the stack, and updating each once a tap (the order below) stored it again after
    // every multiply-add. Each sum runs over the taps in the same order as below.
    // (Steps of 2 or 4 channels, as conv3x3_small takes, were no faster here.)
    for (int ci = 0; ci < p.Ci; ++ci, xbase += plane4) {
      vec4 wts[9][CO4];
      [[unroll]] for (int tap = 0; tap < 9; ++tap)
        [[unroll]] for (int c = 0; c < CO4; ++c) { FETCH_W(wts[tap], wbase + ((ci * 9 + tap) * p.bw4 + c) / WT, c); }
      float seg[S * (ROWS - 1) + 3][4 * MID + 8];  // seg[r]: input row S * oy0 + r - PAD
      [[unroll]] for (int r = 0; r < S * (ROWS - 1) + 3; ++r) INPUT_ROW(seg[r], S * oy0 + r - PAD)
      [[unroll]] for (int r = 0; r < ROWS; ++r)
        [[unroll]] for (int j = 0; j < TN; ++j) {
          vec4 a[CO4];
          [[unroll]] for (int c = 0; c < CO4; ++c) a[c] = acc[r][j][c];
          [[unroll]] for (int tap = 0; tap < 9; ++tap) {
            const float xv = seg[S * r + tap / 3][4 + S * j + tap % 3 - PAD];
            [[unroll]] for (int c = 0; c < CO4; ++c) a[c] = fma(vec4(xv), wts[tap][c], a[c]);
          }
          [[unroll]] for (int c = 0; c < CO4; ++c) acc[r][j][c] = a[c];
        }
    }
  } else {
    for (int ci = 0; ci < p.Ci; ++ci, xbase += plane4) {
      // tiles of several rows fetch the channel's 9 taps once; single rows fetch each
      // tap where it is used (fewer live registers)
      vec4 wts[9][CO4];
      if (ROWS > 1) {
        [[unroll]] for (int tap = 0; tap < 9; ++tap)
          [[unroll]] for (int c = 0; c < CO4; ++c) { FETCH_W(wts[tap], wbase + ((ci * 9 + tap) * p.bw4 + c) / WT, c); }
      }
      [[unroll]] for (int r = 0; r < S * (ROWS - 1) + 3; ++r) {
        float seg[4 * MID + 8];
        INPUT_ROW(seg, S * oy0 + r - PAD)
        // input row r feeds output row (r - ky) / S through kernel row ky
        [[unroll]] for (int ky = 0; ky < 3; ++ky) {
          const int orow = (r - ky) / S;
          if (r < ky || (r - ky) % S != 0 || orow >= ROWS) continue;
          [[unroll]] for (int kx = 0; kx < 3; ++kx) {
            vec4 w[CO4];
            [[unroll]] for (int c = 0; c < CO4; ++c) {
              if (ROWS > 1) w[c] = wts[ky * 3 + kx][c];
              else { FETCH_W(w, wbase + (((ci * 3 + ky) * 3 + kx) * p.bw4 + c) / WT, c); }
            }
            [[unroll]] for (int j = 0; j < TN; ++j) {
              float xv = seg[4 + S * j + kx - PAD];
              [[unroll]] for (int c = 0; c < CO4; ++c) acc[orow][j][c] = fma(vec4(xv), w[c], acc[orow][j][c]);
            }
          }
        }
      }
    }
  }

  // acc is only ever indexed by constants (it stays in registers); the epilogue reads
  // its copy, sums (store_row)
  [[unroll]] for (int r = 0; r < ROWS; ++r)
    [[unroll]] for (int j = 0; j < TN; ++j)
      [[unroll]] for (int c = 0; c < CO4; ++c) sums[r][j][c] = acc[r][j][c];
  [[unroll]] for (int c = 0; c < 4 * CO4; ++c)
    bias_c[c] = p.bias_on == 1 ? LOAD(BIASV, p.bias_off + min(co0 + c, p.Co - 1)) : 0.0;
  EACH_ROW(r, ROWS, store_row(r, co0, oy0, ox0, b));
}
