#version 450
#extension GL_GOOGLE_include_directive : require
// upsample_nearest.comp for exactly twice the size and even input rows (the U-Net's
// and VAE's upsamplers): each item is one vec4 texel of output, 4 pixels of a row,
// copied from 2 input pixels that share a texel (W even puts them at an even
// element). Output rows of all planes run as one axis (input row = output row / 2);
// the row and column of an item follow the grid stride by addition
// (GRID_LOOP_ROWS) instead of three integer divisions per pixel.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X4);
OUTPUT4(1, Y);
layout(push_constant) uniform P { uint n4, d4, W, x_off, y_off4; } p;  // d4: texels per output row; x_off in elements

void main() {
  GRID_LOOP_ROWS(i, rc, p.n4, p.d4) {
    const uint e = p.x_off + (rc.row >> 1) * p.W + 2u * rc.col;  // even: the pair is .xy or .zw of one texel
    const vec4 t = texelFetch(X4, int(e >> 2));
    const vec2 v = (e & 2u) == 0u ? t.xy : t.zw;
    STORE4(Y, p.y_off4 + i, vec4(v.x, v.x, v.y, v.y));
  }
}
