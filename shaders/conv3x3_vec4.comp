#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// 3x3, stride-1, pad-1 convolution for rows that are whole vec4 texels (W % TN == 0,
// tiles of TN = 8 or 4 output pixels within a row, 8 output channels). Each
// invocation fetches, per (input channel, kernel row), the TN + 8 input values
// around its pixels as TN/4 + 2 vec4 texels and reuses them for the 3 kernel
// columns; the weights come pre-transposed to [Ci*9, Co] so 8 output channels are
// 2 vec4 fetches. With TN = 8, 10 fetches feed 192 FMAs (the general kernel needs 48).
#include "common.glsl"
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const int HAS_BIAS = 1;
layout(constant_id = 3) const int RESIDUAL = 0;
layout(constant_id = 4) const int TN = 8;  // pixels per invocation: 8 or 4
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
} p;

void main() {
  const int tiles_per_row = p.Wd / TN;
  const int tile = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int co0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * 8;
  const int b = int(gl_WorkGroupID.z);
  const int oy = tile / tiles_per_row, ox0 = (tile % tiles_per_row) * TN;
  if (oy >= p.H || co0 >= p.Co) return;
  const bool has_left = ox0 > 0, has_right = ox0 + TN < p.Wd;
  const int row4 = p.Wd >> 2, plane4 = p.H * row4, co4 = p.Co >> 2;

  vec4 acc[TN][2];
  [[unroll]] for (int j = 0; j < TN; ++j) acc[j][0] = acc[j][1] = vec4(0.0);

  int xbase = p.x_off4 + b * p.x_sb4 + (ox0 >> 2);
  int wbase = p.w_off4 + (co0 >> 2);
  for (int ci = 0; ci < p.Ci; ++ci, xbase += plane4) {
    [[unroll]] for (int ky = 0; ky < 3; ++ky) {
      const int iy = oy + ky - 1;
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
      [[unroll]] for (int kx = 0; kx < 3; ++kx) {
        const int wk = wbase + ((ci * 3 + ky) * 3 + kx) * co4;
        vec4 w0 = texelFetch(W4, wk), w1 = texelFetch(W4, wk + 1);
        [[unroll]] for (int j = 0; j < TN; ++j) {
          float xv = seg[j + kx + 3];
          acc[j][0] = fma(vec4(xv), w0, acc[j][0]);
          acc[j][1] = fma(vec4(xv), w1, acc[j][1]);
        }
      }
    }
  }

  const int npix = p.H * p.Wd;
  // unrolled so acc is only ever indexed by constants (it stays in registers)
  [[unroll]] for (int c = 0; c < 8; ++c) {
    const int co = co0 + c;  // Co % 8 == 0: always in range
    const float bias = HAS_BIAS == 1 ? LOAD(BIASV, p.bias_off + co) : 0.0;
    [[unroll]] for (int j = 0; j < TN; ++j) {
      const int o = b * p.y_sb + co * npix + oy * p.Wd + ox0 + j;
      float v = acc[j][c >> 2][c & 3] + bias;
      if (RESIDUAL == 1) v = LOAD(R, p.r_off + o) + v;
      STORE(Y, p.y_off + o, v / p.div);
    }
  }
}
