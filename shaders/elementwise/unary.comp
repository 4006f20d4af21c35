#version 450
#extension GL_GOOGLE_include_directive : require
// out[i] = f(x[i]) for f = identity*scale, SiLU or GELU.
#include "common.glsl"
layout(local_size_x = WG1) in;
layout(constant_id = 0) const int MODE = 0;  // 0 scale, 1 silu, 2 gelu
INPUT(0, X);
OUTPUT(1, Y);
layout(push_constant) uniform P { uint n, x_off, y_off; float scale; } p;

void main() {
  GRID_LOOP(i, p.n) {
    float x = LOAD(X, p.x_off + i);
    float y = MODE == 1 ? silu(x) : (MODE == 2 ? gelu(x) : x * p.scale);
    STORE(Y, p.y_off + i, y);
  }
}
