#version 450
#extension GL_GOOGLE_include_directive : require
// copy_slice.comp for rows of whole vec4 texels (inner_in, inner_out and the first
// column multiples of 4, aligned windows): each item is one texel, and its row and
// column follow the grid stride by addition (as geglu_vec4.comp) instead of two
// integer divisions per element.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X4);
OUTPUT4(1, Y);
layout(push_constant) uniform P { uint n4, in4, out4, x_off4, y_off4; } p;  // in texels

void main() {
  const uint stride = gl_NumWorkGroups.x * WG1;
  const uint stride_rows = stride / p.in4, stride_cols = stride % p.in4;
  uint i = gl_WorkGroupID.x * WG1 + gl_LocalInvocationID.x;
  uint row = i / p.in4, c = i % p.in4;
  for (; i < p.n4; i += stride) {
    STORE4(Y, p.y_off4 + row * p.out4 + c, texelFetch(X4, int(p.x_off4 + i)));
    row += stride_rows, c += stride_cols;
    if (c >= p.in4) c -= p.in4, ++row;
  }
}
