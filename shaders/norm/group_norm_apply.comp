#version 450
#extension GL_GOOGLE_include_directive : require
// GroupNorm, step 3 of 3: y = (x - mean) * rstd * gamma + beta, then SiLU when
// asked, over vec4 texels (H * W % 4 == 0, so a texel never straddles channels).
// CPU devices (PER_LANE = 1): one invocation per chunk of step 1, no barriers;
// GPUs: lanes on consecutive texels with a grid stride.
#include "common.glsl"
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int SILU = 0;
layout(constant_id = 2) const int PER_LANE = 1;
INPUT(0, X4);
INPUT(1, R);  // [slices, 2]: mean, rstd
INPUT(2, GAMMA);
INPUT(3, BETA);
OUTPUT4(4, Y);  // texels, as X4
layout(push_constant) uniform P { uint slice4, chunk4, per_slice, chunks, hw4, cpg, G, slice0; uint x_off4, r_off, g_off, b_off, y_off4; } p;

void apply(uint t) {  // texel t of the window
  const uint slice = t / p.slice4, c = ((p.slice0 + slice) % p.G) * p.cpg + (t % p.slice4) / p.hw4;
  const float mean = LOAD(R, p.r_off + 2 * slice), rstd = LOAD(R, p.r_off + 2 * slice + 1);
  const float a = rstd * LOAD(GAMMA, p.g_off + c), b = LOAD(BETA, p.b_off + c);
  const vec4 v = (texelFetch(X4, int(p.x_off4 + t)) - mean) * a + b;
  STORE4(Y, p.y_off4 + t, SILU == 1 ? vec4(silu(v.x), silu(v.y), silu(v.z), silu(v.w)) : v);
}

void main() {
  if (PER_LANE == 1) {
    // the chunk's slice is fixed and its channel changes every hw4 texels: no
    // per-texel divisions (lavapipe runs vector integer division lane by lane).
    // (Lanes on consecutive texels of one chunk, so a SIMD store is contiguous,
    // measured the same on lavapipe: its texel stores go lane by lane either way.)
    const uint chunk = gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (chunk >= p.chunks) return;
    const uint slice = chunk / p.per_slice, part = chunk % p.per_slice;
    const uint first = part * p.chunk4, end = slice * p.slice4 + min(first + p.chunk4, p.slice4);
    const float mean = LOAD(R, p.r_off + 2 * slice), rstd = LOAD(R, p.r_off + 2 * slice + 1);
    uint c = ((p.slice0 + slice) % p.G) * p.cpg + first / p.hw4, t = slice * p.slice4 + first;
    uint stop = min(end, t + p.hw4 - first % p.hw4);
    while (t < end) {
      const float a = rstd * LOAD(GAMMA, p.g_off + c), b = LOAD(BETA, p.b_off + c);
      for (; t < stop; ++t) {
        const vec4 v = (texelFetch(X4, int(p.x_off4 + t)) - mean) * a + b;
        STORE4(Y, p.y_off4 + t, SILU == 1 ? vec4(silu(v.x), silu(v.y), silu(v.z), silu(v.w)) : v);
      }
      ++c;
      stop = min(end, t + p.hw4);
    }
  } else {
    const uint total = (p.chunks / p.per_slice) * p.slice4;
    for (uint t = gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x; t < total;
         t += gl_NumWorkGroups.x * gl_WorkGroupSize.x)
      apply(t);
  }
}
