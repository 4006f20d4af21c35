#version 450
#extension GL_GOOGLE_include_directive : require
// out = (a OP b) * scale with numpy broadcasting over (up to) 4 collapsed dimensions:
// strides of a broadcast dimension are 0.
#include "common.glsl"
layout(local_size_x = WG1) in;
layout(constant_id = 0) const int OP = 0;  // 0 add, 1 mul, 2 sub
INPUT(0, A);
INPUT(1, B);
OUTPUT(2, Y);
layout(push_constant) uniform P {
  uint n;
  uint d1, d2, d3;           // sizes of dims 1..3 (dim 0 follows from n)
  uint as0, as1, as2, as3;   // strides of a
  uint bs0, bs1, bs2, bs3;   // strides of b
  uint a_off, b_off, y_off;
  float scale;
} p;

void main() {
  GRID_LOOP(i, p.n) {
    uint i3 = i % p.d3, r = i / p.d3;
    uint i2 = r % p.d2; r /= p.d2;
    uint i1 = r % p.d1;
    uint i0 = r / p.d1;
    float a = LOAD(A, p.a_off + i0 * p.as0 + i1 * p.as1 + i2 * p.as2 + i3 * p.as3);
    float b = LOAD(B, p.b_off + i0 * p.bs0 + i1 * p.bs1 + i2 * p.bs2 + i3 * p.bs3);
    float y = OP == 1 ? a * b : (OP == 2 ? a - b : a + b);
    STORE(Y, p.y_off + i, y * p.scale);
  }
}
