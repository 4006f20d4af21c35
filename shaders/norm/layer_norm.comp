#version 450
#extension GL_GOOGLE_include_directive : require
// LayerNorm over the last dimension, one invocation per row (rows are many:
// one per token), fp32 statistics in two passes.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X);
INPUT(1, GAMMA);
INPUT(2, BETA);
OUTPUT(3, Y);
layout(push_constant) uniform P { uint rows, C, x_off, y_off, g_off, b_off; float eps; } p;

void main() {
  GRID_LOOP(row, p.rows) {
    uint base = row * p.C;
    float s = 0.0;
    for (uint c = 0; c < p.C; ++c) s += LOAD(X, p.x_off + base + c);
    float mean = s / float(p.C);
    float q = 0.0;
    for (uint c = 0; c < p.C; ++c) {
      float d = LOAD(X, p.x_off + base + c) - mean;
      q += d * d;
    }
    float rstd = inversesqrt(q / float(p.C) + p.eps);
    for (uint c = 0; c < p.C; ++c) {
      float y = (LOAD(X, p.x_off + base + c) - mean) * rstd * LOAD(GAMMA, p.g_off + c) + LOAD(BETA, p.b_off + c);
      STORE(Y, p.y_off + base + c, y);
    }
  }
}
