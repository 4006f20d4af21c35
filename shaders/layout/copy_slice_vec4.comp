#version 450
#extension GL_GOOGLE_include_directive : require
// copy_slice.comp for rows of whole vec4 texels (inner_in, inner_out and the first
// column multiples of 4, aligned windows): each item is one texel, and its row and
// column follow the grid stride by addition (GRID_LOOP_ROWS) instead of two integer
// divisions per element.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X4);
OUTPUT4(1, Y);
layout(push_constant) uniform P { uint n4, in4, out4, x_off4, y_off4; } p;  // in texels

void main() {
  GRID_LOOP_ROWS(i, rc, p.n4, p.in4) STORE4(Y, p.y_off4 + rc.row * p.out4 + rc.col, texelFetch(X4, int(p.x_off4 + i)));
}
