#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Input transform of the Winograd F(4x4, 3x3) convolution (stride 1, padding 1):
// each invocation takes the 6x6 patch under one 4x4 output tile of 4 channels
// and writes V[xi][t][c] = (B^T d B)[xi], xi = 6 * row + column, for those channels
// as vec4 texels (the 4 channels). The patch's rows are read as vec4 texels: one to
// the left of the tile's 4 pixels (its last element), the tile's own, one to the
// right (its first); outside the image (the borders, rows past a last tile row
// that H does not fill) is zero. W % 4 == 0, so a tile is one texel.
#include "common.glsl"
layout(local_size_x = 8, local_size_y = 8) in;  // x: channel quads, y: tiles
INPUT(0, X4);
OUTPUT4(1, V);
#include "winograd.glsl"

// B^T applied to 6 values (Lavin and Gray's F(4x4, 3x3), points 0, +-1, +-2)
vec4[6] bt(vec4 d[6]) {
  return vec4[6](4.0 * d[0] - 5.0 * d[2] + d[4], -4.0 * (d[1] + d[2]) + d[3] + d[4], 4.0 * (d[1] - d[2]) - d[3] + d[4],
                 2.0 * (d[3] - d[1]) - d[2] + d[4], 2.0 * (d[1] - d[3]) - d[2] + d[4], 4.0 * d[1] - 5.0 * d[3] + d[5]);
}

void main() {
  const int q = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int t = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y);
  if (4 * q >= p.Ci || t >= p.nt) return;
  const int tg = p.t0 + t, b = tg / p.tiles, tt = tg % p.tiles, ty = tt / p.tiles_x, tx = tt % p.tiles_x;
  const int row4 = p.Wd >> 2, plane4 = p.H * row4;
  const bool has_left = tx > 0, has_right = tx + 1 < p.tiles_x;

  // d[r][j]: patch row r, column j; the 4 components are the 4 channels
  vec4 d[6][6];
  [[unroll]] for (int c = 0; c < 4; ++c) {
    const int base = p.x_off4 + b * p.x_sb4 + (4 * q + c) * plane4 + tx;
    [[unroll]] for (int r = 0; r < 6; ++r) {
      const int iy = 4 * ty - 1 + r;
      const bool ok = iy >= 0 && iy < p.H;
      const int i = base + (ok ? iy : 0) * row4;
      vec4 mid = texelFetch(X4, i);
      float left = texelFetch(X4, has_left ? i - 1 : i).w, right = texelFetch(X4, has_right ? i + 1 : i).x;
      if (!ok) mid = vec4(0.0);
      d[r][0][c] = ok && has_left ? left : 0.0;
      d[r][1][c] = mid.x, d[r][2][c] = mid.y, d[r][3][c] = mid.z, d[r][4][c] = mid.w;
      d[r][5][c] = ok && has_right ? right : 0.0;
    }
  }
  // along each row, then down each column
  vec4 e[6][6];
  [[unroll]] for (int r = 0; r < 6; ++r) e[r] = bt(d[r]);
  const int ci4 = p.Ci >> 2;
  [[unroll]] for (int j = 0; j < 6; ++j) {
    vec4 col[6] = bt(vec4[6](e[0][j], e[1][j], e[2][j], e[3][j], e[4][j], e[5][j]));
    [[unroll]] for (int i = 0; i < 6; ++i) STORE4(V, p.v_off4 + ((i * 6 + j) * p.nt + t) * ci4 + q, col[i]);
  }
}
