#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Output transform of the Winograd F(4x4, 3x3) convolution: each invocation reads
// M[xi][t][c] for the 36 xi of one tile and 4 channels (vec4 texels, the 4
// channels), computes the 4x4 outputs A^T M A, adds the bias, the residual and
// divides as the direct kernel does ((conv + bias + residual) / div), and writes
// each channel's 4 rows as vec4 texels along W; rows past the image (a last tile
// row that H does not fill) are not written.
#include "common.glsl"
layout(local_size_x = 8, local_size_y = 8) in;  // x: channel quads, y: tiles
layout(constant_id = 0) const int HAS_BIAS = 1;
layout(constant_id = 1) const int RESIDUAL = 0;
INPUT(0, M4);
INPUT(1, BIASV);
INPUT(2, R4);
OUTPUT4(3, Y);
#define WINOGRAD_OUTPUT
#include "winograd.glsl"

// A^T applied to 6 values
vec4[4] at(vec4 m[6]) {
  return vec4[4](m[0] + m[1] + m[2] + m[3] + m[4], m[1] - m[2] + 2.0 * (m[3] - m[4]), m[1] + m[2] + 4.0 * (m[3] + m[4]),
                 m[1] - m[2] + 8.0 * (m[3] - m[4]) + m[5]);
}

void main() {
  const int q = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int t = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y);
  if (4 * q >= p.Co || t >= p.nt) return;
  const int tg = p.t0 + t, b = tg / p.tiles, tt = tg % p.tiles, ty = tt / p.tiles_x, tx = tt % p.tiles_x;
  const int co4 = p.Co >> 2;

  vec4 e[6][4];  // A^T along each row of M
  [[unroll]] for (int i = 0; i < 6; ++i) {
    vec4 m[6];
    [[unroll]] for (int j = 0; j < 6; ++j) m[j] = texelFetch(M4, p.m_off4 + ((i * 6 + j) * p.nt + t) * co4 + q);
    e[i] = at(m);
  }
  vec4 o[4][4];  // o[row][column], components = channels
  [[unroll]] for (int j = 0; j < 4; ++j) {
    vec4 col[4] = at(vec4[6](e[0][j], e[1][j], e[2][j], e[3][j], e[4][j], e[5][j]));
    [[unroll]] for (int i = 0; i < 4; ++i) o[i][j] = col[i];
  }
  [[unroll]] for (int c = 0; c < 4; ++c)
    [[unroll]] for (int i = 0; i < 4; ++i)
      store_output_row(b, 4 * q + c, 4 * ty + i, tx, vec4(o[i][0][c], o[i][1][c], o[i][2][c], o[i][3][c]));
}
