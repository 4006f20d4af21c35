#version 450
#extension GL_GOOGLE_include_directive : require
// binary.comp for outputs that collapse to [rows, D], D % 4 == 0, each operand
// either a full [rows, D] (row stride a multiple of 4) or one value per row (the
// time embedding added over a feature map): each item is one output texel, and its
// row and column follow the grid stride by addition (as geglu_vec4.comp) instead of
// four integer divisions per element.
#include "common.glsl"
layout(local_size_x = WG1) in;
layout(constant_id = 0) const int OP = 0;       // 0 add, 1 mul, 2 sub
layout(constant_id = 1) const int A_FULL = 1;  // 1: a is [rows, D]; 0: one value a row
layout(constant_id = 2) const int B_FULL = 1;
INPUT(0, A4);
INPUT(1, B4);
OUTPUT4(2, Y);
// offsets and row strides in elements (full operands: multiples of 4)
layout(push_constant) uniform P { uint n4, d4, a_off, a_row, b_off, b_row, y_off4; float scale; } p;

vec4 operand(const int full, uint off, uint row_stride, uint row, uint c, const bool is_a) {
  const uint e = off + row * row_stride;
  if (full == 1) return is_a ? texelFetch(A4, int((e >> 2) + c)) : texelFetch(B4, int((e >> 2) + c));
  return vec4(is_a ? texelFetch(A4, int(e >> 2))[e & 3u] : texelFetch(B4, int(e >> 2))[e & 3u]);
}

void main() {
  const uint stride = gl_NumWorkGroups.x * WG1;
  const uint stride_rows = stride / p.d4, stride_cols = stride % p.d4;
  uint i = gl_WorkGroupID.x * WG1 + gl_LocalInvocationID.x;
  uint row = i / p.d4, c = i % p.d4;
  for (; i < p.n4; i += stride) {
    const vec4 a = operand(A_FULL, p.a_off, p.a_row, row, c, true);
    const vec4 b = operand(B_FULL, p.b_off, p.b_row, row, c, false);
    const vec4 y = OP == 1 ? a * b : (OP == 2 ? a - b : a + b);
    STORE4(Y, p.y_off4 + i, y * p.scale);
    row += stride_rows, c += stride_cols;
    if (c >= p.d4) c -= p.d4, ++row;
  }
}
