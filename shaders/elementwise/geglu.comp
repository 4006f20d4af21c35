#version 450
#extension GL_GOOGLE_include_directive : require
// diffusers GEGLU after its projection: x = [rows, 2*D] -> out = x[:, :D] * gelu(x[:, D:]).
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X);
OUTPUT(1, Y);
layout(push_constant) uniform P { uint n, d, x_off, y_off; } p;

void main() {
  GRID_LOOP(i, p.n) {
    uint row = i / p.d, c = i % p.d;
    uint base = p.x_off + row * 2u * p.d + c;
    float h = LOAD(X, base);
    float g = LOAD(X, base + p.d);
    STORE(Y, p.y_off + i, h * gelu(g));
  }
}
