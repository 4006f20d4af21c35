#version 450
#extension GL_GOOGLE_include_directive : require
// Copies a tensor viewed as [outer, inner_in] into columns [col, col + inner_in)
// of an output viewed as [outer, inner_out]: one input of a concatenation.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X);
OUTPUT(1, Y);
layout(push_constant) uniform P { uint n, inner_in, inner_out, col, x_off, y_off; } p;

void main() {
  GRID_LOOP(i, p.n) {
    uint row = i / p.inner_in, c = i % p.inner_in;
    STORE(Y, p.y_off + row * p.inner_out + p.col + c, LOAD(X, p.x_off + i));
  }
}
