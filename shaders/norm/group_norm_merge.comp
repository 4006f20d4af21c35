#version 450
#extension GL_GOOGLE_include_directive : require
// GroupNorm, step 2 of 3: each slice's chunk statistics merged (Chan et al.'s
// parallel variance) into its mean and 1 / sqrt(variance + eps). One invocation per
// slice; the chunks' texel counts follow from slice4 and chunk4 as in step 1.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, S);   // [chunks, 2]: mean, M2
OUTPUT(1, R);  // [slices, 2]: mean, rstd
layout(push_constant) uniform P { uint slice4, chunk4, per_slice, slices, s_off, r_off; float eps; } p;

// elements in chunk c of a slice (the last may be shorter)
float chunk_elements(uint c) { return float(4 * min(p.chunk4, p.slice4 - c * p.chunk4)); }

void main() {
  GRID_LOOP(slice, p.slices) {
    // the mean as the first chunk's plus the others' weighted offsets from it, so a
    // sum of large values never cancels
    const uint c0 = slice * p.per_slice;
    const float m0 = LOAD(S, p.s_off + 2 * c0);
    float off = 0.0;
    for (uint c = 1; c < p.per_slice; ++c)
      off += chunk_elements(c) * (LOAD(S, p.s_off + 2 * (c0 + c)) - m0);
    const float n = float(4 * p.slice4), mean = m0 + off / n;
    float m2 = 0.0;
    for (uint c = 0; c < p.per_slice; ++c) {
      const float d = LOAD(S, p.s_off + 2 * (c0 + c)) - mean;
      m2 += LOAD(S, p.s_off + 2 * (c0 + c) + 1) + chunk_elements(c) * d * d;
    }
    STORE(R, p.r_off + 2 * slice, mean);
    STORE(R, p.r_off + 2 * slice + 1, inversesqrt(m2 / n + p.eps));
  }
}
