#version 450
#extension GL_GOOGLE_include_directive : require
// geglu.comp for rows of whole vec4 texels (D % 4 == 0, aligned windows): each item
// is 4 outputs, read as two vec4 fetches and written as one vec4 store. The row and
// column of an item follow the grid stride by addition (GRID_LOOP_ROWS: a division
// per item cost more than the GELU).
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X4);
OUTPUT4(1, Y);
layout(push_constant) uniform P { uint n4, d4, x_off4, y_off4; } p;  // in texels

void main() {
  GRID_LOOP_ROWS(i, rc, p.n4, p.d4) {
    const uint base = p.x_off4 + rc.row * 2u * p.d4 + rc.col;
    const vec4 h = texelFetch(X4, int(base)), g = texelFetch(X4, int(base + p.d4));
    STORE4(Y, p.y_off4 + i, h * gelu4(g));
  }
}
