#version 450
#extension GL_GOOGLE_include_directive : require
// binary.comp for outputs that collapse to [rows, D], D % 4 == 0, each operand
// either a full [rows, D] (row stride a multiple of 4) or one value per row (the
// time embedding added over a feature map): each item is one output texel, and its
// row and column follow the grid stride by addition (GRID_LOOP_ROWS) instead of four
// integer divisions per element.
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
  GRID_LOOP_ROWS(i, rc, p.n4, p.d4) {
    const vec4 a = operand(A_FULL, p.a_off, p.a_row, rc.row, rc.col, true);
    const vec4 b = operand(B_FULL, p.b_off, p.b_row, rc.row, rc.col, false);
    const vec4 y = OP == 1 ? a * b : (OP == 2 ? a - b : a + b);
    STORE4(Y, p.y_off4 + i, y * p.scale);
  }
}
