#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// 3x3, stride-1, pad-1 convolution for rows that are whole vec4 texels (W % TN == 0).
// Each invocation computes a tile of ROWS output rows x TN pixels (TN = 8 or 4) x
// 4 * CO4 output channels. Per input channel it fetches the TN + 8 input values
// around each of its ROWS + 2 input rows as TN/4 + 2 vec4 texels and reuses them for
// the 3 kernel columns and every output row they touch; the weights come
// pre-transposed to [Ci*9, Co] so 4 output channels of one tap are one vec4 fetch.
// ROWS = 1, TN = 8, CO4 = 2: 10 fetches feed 192 FMAs. ROWS = 4: 42 fetches feed
// 1152 FMAs (conv2d.cpp says where each is used).
#include "common.glsl"
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const int HAS_BIAS = 1;
layout(constant_id = 3) const int RESIDUAL = 0;
layout(constant_id = 4) const int TN = 8;   // pixels per row of a tile: 8 or 4
layout(constant_id = 5) const int ROWS = 1; // output rows per tile
layout(constant_id = 6) const int CO4 = 2;  // output channels per invocation, in fours
INPUT(0, X4);
INPUT(1, W4);
INPUT(2, BIASV);
INPUT(3, R);
OUTPUT(4, Y);
layout(push_constant) uniform P {
  int Ci, H, Wd, Co;
  int x_off4, x_sb4, w_off4;  // in texels
  int bias_off, r_off, y_off, y_sb;
  float div;
  int samples;
} p;

void main() {
  // x runs over the tiles of every sample, so the lanes that share a weight fetch
  // (the same output channels) can be tiles of different samples in small images
  const int tiles_per_row = p.Wd / TN, tiles = (p.H + ROWS - 1) / ROWS * tiles_per_row;
  const int gtile = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int co0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * 4 * CO4;
  const int b = gtile / tiles, tile = gtile % tiles;
  const int oy0 = (tile / tiles_per_row) * ROWS, ox0 = (tile % tiles_per_row) * TN;
  if (b >= p.samples || co0 >= p.Co) return;
  const bool has_left = ox0 > 0, has_right = ox0 + TN < p.Wd;
  const int row4 = p.Wd >> 2, plane4 = p.H * row4, co4 = p.Co >> 2;

  vec4 acc[ROWS][TN][CO4];
  [[unroll]] for (int r = 0; r < ROWS; ++r)
    [[unroll]] for (int j = 0; j < TN; ++j)
      [[unroll]] for (int c = 0; c < CO4; ++c) acc[r][j][c] = vec4(0.0);

  int xbase = p.x_off4 + b * p.x_sb4 + (ox0 >> 2);
  int wbase = p.w_off4 + (co0 >> 2);
  for (int ci = 0; ci < p.Ci; ++ci, xbase += plane4) {
    // tiles of several rows fetch the channel's 9 taps once; single rows fetch each
    // tap where it is used (fewer live registers)
    vec4 wts[9][CO4];
    if (ROWS > 1) {
      [[unroll]] for (int tap = 0; tap < 9; ++tap)
        [[unroll]] for (int c = 0; c < CO4; ++c) wts[tap][c] = texelFetch(W4, wbase + (ci * 9 + tap) * co4 + c);
    }
    [[unroll]] for (int r = 0; r < ROWS + 2; ++r) {
      const int iy = oy0 + r - 1;
      const bool row_ok = iy >= 0 && iy < p.H;
      const int t = xbase + (row_ok ? iy : 0) * row4;
      // texels: one left of the tile, TN / 4 under it, one right of it
      vec4 tx[TN / 4 + 2];
      tx[0] = texelFetch(X4, has_left ? t - 1 : t);
      [[unroll]] for (int q = 0; q < TN / 4; ++q) tx[q + 1] = texelFetch(X4, t + q);
      tx[TN / 4 + 1] = texelFetch(X4, has_right ? t + TN / 4 : t);
      if (!has_left) tx[0] = vec4(0.0);
      if (!has_right) tx[TN / 4 + 1] = vec4(0.0);
      float seg[TN + 8];
      [[unroll]] for (int q = 0; q < TN / 4 + 2; ++q) {
        vec4 v = row_ok ? tx[q] : vec4(0.0);
        seg[4 * q] = v.x, seg[4 * q + 1] = v.y, seg[4 * q + 2] = v.z, seg[4 * q + 3] = v.w;
      }
      // input row r feeds output row r - ky through kernel row ky
      [[unroll]] for (int ky = 0; ky < 3; ++ky) {
        const int orow = r - ky;
        if (orow < 0 || orow >= ROWS) continue;
        [[unroll]] for (int kx = 0; kx < 3; ++kx) {
          vec4 w[CO4];
          [[unroll]] for (int c = 0; c < CO4; ++c) {
            if (ROWS > 1) w[c] = wts[ky * 3 + kx][c];
            else w[c] = texelFetch(W4, wbase + ((ci * 3 + ky) * 3 + kx) * co4 + c);
          }
          [[unroll]] for (int j = 0; j < TN; ++j) {
            float xv = seg[j + kx + 3];
            [[unroll]] for (int c = 0; c < CO4; ++c) acc[orow][j][c] = fma(vec4(xv), w[c], acc[orow][j][c]);
          }
        }
      }
    }
  }

  const int npix = p.H * p.Wd;
  // unrolled so acc is only ever indexed by constants (it stays in registers)
  [[unroll]] for (int r = 0; r < ROWS; ++r) {
    const int oy = oy0 + r;
    if (oy >= p.H) break;
    [[unroll]] for (int c = 0; c < 4 * CO4; ++c) {
      const int co = co0 + c;  // Co % (4 * CO4) == 0: always in range
      const float bias = HAS_BIAS == 1 ? LOAD(BIASV, p.bias_off + co) : 0.0;
      [[unroll]] for (int j = 0; j < TN; ++j) {
        const int o = b * p.y_sb + co * npix + oy * p.Wd + ox0 + j;
        float v = acc[r][j][c >> 2][c & 3] + bias;
        if (RESIDUAL == 1) v = LOAD(R, p.r_off + o) + v;
        STORE(Y, p.y_off + o, v / p.div);
      }
    }
  }
}
