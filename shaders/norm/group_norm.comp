#version 450
#extension GL_GOOGLE_include_directive : require
// GroupNorm over NCHW: mean, then variance around it (two passes, fp32
// statistics), then the affine output, optionally followed by SiLU (the pair
// every SD resnet block starts with). Two mappings, chosen by PER_LANE:
//   0 (GPUs): one workgroup per (sample, group) slice, reduced in shared memory;
//   1 (CPU devices): one invocation per slice, no barriers (lavapipe runs
//     workgroup barriers as coroutine switches, which cost more than the math).
#include "common.glsl"
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int SILU = 0;
layout(constant_id = 2) const int PER_LANE = 0;
INPUT(0, X);
INPUT(1, GAMMA);
INPUT(2, BETA);
OUTPUT(3, Y);
// Slices are numbered from slice0 within the window.
layout(push_constant) uniform P { uint C, HW, G, x_off, y_off, g_off, b_off, slice0, slices; float eps; } p;

shared float partial[256];

float reduce_sum(float v) {
  if (PER_LANE == 1) return v;
  uint t = gl_LocalInvocationID.x;
  partial[t] = v;
  barrier();
  for (uint s = gl_WorkGroupSize.x / 2; s > 0; s >>= 1) {
    if (t < s) partial[t] += partial[t + s];
    barrier();
  }
  float total = partial[0];
  barrier();
  return total;
}

void main() {
  uint slice = PER_LANE == 1 ? gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x : gl_WorkGroupID.x;
  uint t = PER_LANE == 1 ? 0 : gl_LocalInvocationID.x;
  uint step = PER_LANE == 1 ? 1 : gl_WorkGroupSize.x;
  bool live = slice < p.slices;  // (PER_LANE only: whole workgroups are live otherwise)
  uint g = (p.slice0 + slice) % p.G;
  uint cpg = p.C / p.G;
  uint count = live ? cpg * p.HW : 0;
  uint base = slice * cpg * p.HW;

  float s = 0.0;
  for (uint i = t; i < count; i += step) s += LOAD(X, p.x_off + base + i);
  float mean = reduce_sum(s) / float(max(count, 1u));
  float q = 0.0;
  for (uint i = t; i < count; i += step) {
    float d = LOAD(X, p.x_off + base + i) - mean;
    q += d * d;
  }
  float rstd = inversesqrt(reduce_sum(q) / float(max(count, 1u)) + p.eps);
  for (uint i = t; i < count; i += step) {
    uint c = g * cpg + i / p.HW;
    float y = (LOAD(X, p.x_off + base + i) - mean) * rstd * LOAD(GAMMA, p.g_off + c) + LOAD(BETA, p.b_off + c);
    if (SILU == 1) y = silu(y);
    STORE(Y, p.y_off + base + i, y);
  }
}
