#version 450
#extension GL_GOOGLE_include_directive : require
// GroupNorm over NCHW, one workgroup per (sample, group): mean, then variance
// around it (two passes, fp32 statistics), then the affine output, optionally
// followed by SiLU (the pair every SD resnet block starts with).
#include "common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const int SILU = 0;
INPUT(0, X);
INPUT(1, GAMMA);
INPUT(2, BETA);
OUTPUT(3, Y);
// One workgroup per (sample, group) slice; slices are numbered from slice0 within the window.
layout(push_constant) uniform P { uint C, HW, G, x_off, y_off, g_off, b_off, slice0, slices; float eps; } p;

shared float partial[256];

float reduce_sum(float v) {
  uint t = gl_LocalInvocationID.x;
  partial[t] = v;
  barrier();
  for (uint s = 128; s > 0; s >>= 1) {
    if (t < s) partial[t] += partial[t + s];
    barrier();
  }
  float total = partial[0];
  barrier();
  return total;
}

void main() {
  uint slice = gl_WorkGroupID.x;
  if (slice >= p.slices) return;
  uint g = (p.slice0 + slice) % p.G;
  uint cpg = p.C / p.G;
  uint count = cpg * p.HW;
  uint base = slice * count;
  uint t = gl_LocalInvocationID.x;

  float s = 0.0;
  for (uint i = t; i < count; i += 256) s += LOAD(X, p.x_off + base + i);
  float mean = reduce_sum(s) / float(count);
  float q = 0.0;
  for (uint i = t; i < count; i += 256) {
    float d = LOAD(X, p.x_off + base + i) - mean;
    q += d * d;
  }
  float rstd = inversesqrt(reduce_sum(q) / float(count) + p.eps);
  for (uint i = t; i < count; i += 256) {
    uint c = g * cpg + i / p.HW;
    float y = (LOAD(X, p.x_off + base + i) - mean) * rstd * LOAD(GAMMA, p.g_off + c) + LOAD(BETA, p.b_off + c);
    if (SILU == 1) y = silu(y);
    STORE(Y, p.y_off + base + i, y);
  }
}
