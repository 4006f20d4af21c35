#version 450
#extension GL_GOOGLE_include_directive : require
// GroupNorm, step 1 of 3: the mean and the sum of squared deviations (M2) of each
// chunk of every (sample, group) slice, read as vec4 texels. A chunk is `chunk4`
// texels (the slice's last one may be shorter); its sums are taken around the
// chunk's first value, which keeps the fp32 sum of squares from cancelling. Two
// mappings, chosen by PER_LANE:
//   1 (CPU devices): one invocation per chunk, no barriers;
//   0 (GPUs): one workgroup per chunk, lanes on consecutive texels, reduced in
//     shared memory.
#include "common.glsl"
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int PER_LANE = 1;
INPUT(0, X4);
OUTPUT(1, S);  // [chunks, 2]: mean, M2
layout(push_constant) uniform P { uint slice4, chunk4, per_slice, chunks, x_off4, s_off; } p;

shared vec2 partial[256];

void main() {
  const uint chunk = PER_LANE == 1 ? gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x : gl_WorkGroupID.x;
  const uint lane = PER_LANE == 1 ? 0 : gl_LocalInvocationID.x;
  const uint step = PER_LANE == 1 ? 1 : gl_WorkGroupSize.x;
  const bool live = chunk < p.chunks;
  const uint slice = chunk / p.per_slice, part = chunk % p.per_slice;
  const uint t0 = slice * p.slice4 + part * p.chunk4;
  const uint n4 = live ? min(p.chunk4, p.slice4 - part * p.chunk4) : 0;
  const float shift = live ? texelFetch(X4, int(p.x_off4 + t0)).x : 0.0;
  vec4 s1 = vec4(0.0), s2 = vec4(0.0);
  for (uint t = lane; t < n4; t += step) {
    vec4 v = texelFetch(X4, int(p.x_off4 + t0 + t)) - shift;
    s1 += v;
    s2 += v * v;
  }
  vec2 s = vec2(s1.x + s1.y + s1.z + s1.w, s2.x + s2.y + s2.z + s2.w);
  if (PER_LANE == 0) {
    partial[lane] = s;
    barrier();
    for (uint h = gl_WorkGroupSize.x / 2; h > 0; h >>= 1) {
      if (lane < h) partial[lane] += partial[lane + h];
      barrier();
    }
    s = partial[0];
  }
  if (!live || lane != 0) return;
  const float n = float(4 * n4);
  STORE(S, p.s_off + 2 * chunk, shift + s.x / n);
  // a sum of squares past fp32's range stays infinite (rstd then 0, as the one-kernel
  // GroupNorm gives), never inf - inf
  STORE(S, p.s_off + 2 * chunk + 1, isinf(s.y) ? s.y : max(s.y - s.x * (s.x / n), 0.0));
}
