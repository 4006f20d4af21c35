#version 450
#extension GL_GOOGLE_include_directive : require
// upsample_nearest.comp for exactly twice the size and even input rows (the U-Net's
// and VAE's upsamplers): each item is one vec4 texel of output, 4 pixels of a row,
// copied from 2 input pixels that share a texel (W even puts them at an even
// element). Output rows of all planes run as one axis (input row = output row / 2);
// the row and column of an item follow the grid stride by addition, as in
// geglu_vec4.comp, instead of three integer divisions per pixel.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X4);
OUTPUT4(1, Y);
layout(push_constant) uniform P { uint n4, d4, W, x_off, y_off4; } p;  // d4: texels per output row; x_off in elements

void main() {
  const uint stride = gl_NumWorkGroups.x * WG1;
  const uint stride_rows = stride / p.d4, stride_cols = stride % p.d4;
  uint i = gl_WorkGroupID.x * WG1 + gl_LocalInvocationID.x;
  uint row = i / p.d4, c = i % p.d4;
  for (; i < p.n4; i += stride) {
    const uint e = p.x_off + (row >> 1) * p.W + 2u * c;  // even: the pair is .xy or .zw of one texel
    const vec4 t = texelFetch(X4, int(e >> 2));
    const vec2 v = (e & 2u) == 0u ? t.xy : t.zw;
    STORE4(Y, p.y_off4 + i, vec4(v.x, v.x, v.y, v.y));
    row += stride_rows, c += stride_cols;
    if (c >= p.d4) c -= p.d4, ++row;
  }
}
