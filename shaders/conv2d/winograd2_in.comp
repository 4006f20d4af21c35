#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Input transform of the Winograd F(2x2, 3x3) convolution (stride 1, padding 1):
// each invocation takes two 2x2 output tiles side by side, one texel of 4 output
// columns by 2 rows, over 4 channels. Their 4x4 patches share the middle columns:
// per row the texel to the left (its last element), the tiles' own, the one to the
// right (its first). It writes V[xi][t][c] = (B^T d B)[xi], xi = 4 * row + column,
// for both tiles t as vec4 texels (the 4 channels); outside the image (the borders,
// the row past an odd H) is zero. W % 4 == 0, and a dispatch's tiles come in whole
// pairs.
#include "common.glsl"
layout(local_size_x = 8, local_size_y = 8) in;  // x: channel quads, y: tile pairs
INPUT(0, X4);
OUTPUT4(1, V);
#include "winograd.glsl"

// B^T of F(2x2, 3x3) applied to 4 values
vec4[4] bt(vec4 d[4]) { return vec4[4](d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]); }

void main() {
  const int q = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int pair = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y);
  const int t = 2 * pair;  // the left tile, within the dispatch
  if (4 * q >= p.Ci || t >= p.nt) return;
  const int tg = p.t0 + t, b = tg / p.tiles, tt = tg % p.tiles, ty = tt / p.tiles_x, tx4 = tt % p.tiles_x / 2;
  const int row4 = p.Wd >> 2, plane4 = p.H * row4;
  const bool has_left = tx4 > 0, has_right = tx4 + 1 < row4;

  // d[k][r][j]: tile k's patch row r, column j; the 4 components are the 4 channels
  vec4 d[2][4][4];
  [[unroll]] for (int c = 0; c < 4; ++c) {
    const int base = p.x_off4 + b * p.x_sb4 + (4 * q + c) * plane4 + tx4;
    [[unroll]] for (int r = 0; r < 4; ++r) {
      const int iy = 2 * ty - 1 + r;
      const bool ok = iy >= 0 && iy < p.H;
      const int i = base + (ok ? iy : 0) * row4;
      vec4 mid = texelFetch(X4, i);
      float left = texelFetch(X4, has_left ? i - 1 : i).w, right = texelFetch(X4, has_right ? i + 1 : i).x;
      if (!ok) mid = vec4(0.0);
      d[0][r][0][c] = ok && has_left ? left : 0.0;
      d[0][r][1][c] = mid.x, d[0][r][2][c] = mid.y, d[0][r][3][c] = mid.z;
      d[1][r][0][c] = mid.y, d[1][r][1][c] = mid.z, d[1][r][2][c] = mid.w;
      d[1][r][3][c] = ok && has_right ? right : 0.0;
    }
  }
  const int ci4 = p.Ci >> 2;
  [[unroll]] for (int k = 0; k < 2; ++k) {
    // along each row, then down each column
    vec4 e[4][4];
    [[unroll]] for (int r = 0; r < 4; ++r) e[r] = bt(d[k][r]);
    [[unroll]] for (int j = 0; j < 4; ++j) {
      vec4 col[4] = bt(vec4[4](e[0][j], e[1][j], e[2][j], e[3][j]));
      [[unroll]] for (int i = 0; i < 4; ++i) STORE4(V, p.v_off4 + ((i * 4 + j) * p.nt + t + k) * ci4 + q, col[i]);
    }
  }
}
