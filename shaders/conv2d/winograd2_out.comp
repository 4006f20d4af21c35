#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Output transform of the Winograd F(2x2, 3x3) convolution: each invocation reads
// M[xi][t][c] for the 16 xi of two 2x2 tiles side by side and 4 channels (vec4
// texels, the 4 channels), computes their outputs A^T M A, adds the bias, the
// residual and divides as the direct kernel does ((conv + bias + residual) / div),
// and writes each channel's 2 rows of the pair as vec4 texels along W; a row past
// the image (odd H) is not written.
#include "common.glsl"
layout(local_size_x = 8, local_size_y = 8) in;  // x: channel quads, y: tile pairs
layout(constant_id = 0) const int HAS_BIAS = 1;
layout(constant_id = 1) const int RESIDUAL = 0;
INPUT(0, M4);
INPUT(1, BIASV);
INPUT(2, R4);
OUTPUT4(3, Y);
#define WINOGRAD_OUTPUT
#include "winograd.glsl"

// A^T of F(2x2, 3x3) applied to 4 values
vec4[2] at(vec4 m[4]) { return vec4[2](m[0] + m[1] + m[2], m[1] - m[2] - m[3]); }

void main() {
  const int q = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int pair = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y);
  const int t = 2 * pair;  // the left tile, within the dispatch
  if (4 * q >= p.Co || t >= p.nt) return;
  const int tg = p.t0 + t, b = tg / p.tiles, tt = tg % p.tiles, ty = tt / p.tiles_x, tx4 = tt % p.tiles_x / 2;
  const int co4 = p.Co >> 2;

  vec4 o[2][4];  // o[row][column] of the pair's 2 x 4 outputs, components = channels
  [[unroll]] for (int k = 0; k < 2; ++k) {
    vec4 e[4][2];  // A^T along each row of M
    [[unroll]] for (int i = 0; i < 4; ++i) {
      vec4 m[4];
      [[unroll]] for (int j = 0; j < 4; ++j) m[j] = texelFetch(M4, p.m_off4 + ((i * 4 + j) * p.nt + t + k) * co4 + q);
      e[i] = at(m);
    }
    [[unroll]] for (int j = 0; j < 2; ++j) {
      vec4 col[2] = at(vec4[4](e[0][j], e[1][j], e[2][j], e[3][j]));
      o[0][2 * k + j] = col[0], o[1][2 * k + j] = col[1];
    }
  }
  [[unroll]] for (int c = 0; c < 4; ++c)
    [[unroll]] for (int i = 0; i < 2; ++i)
      store_output_row(b, 4 * q + c, 2 * ty + i, tx4, vec4(o[i][0][c], o[i][1][c], o[i][2][c], o[i][3][c]));
}
