#version 450
#extension GL_GOOGLE_include_directive : require
// layer_norm.comp for rows of whole vec4 texels (C % 4 == 0, aligned windows): one
// invocation per row, two passes over it instead of three. The first sums x - k and
// (x - k)^2 around the row's first value k (which keeps the fp32 sum of squares from
// cancelling, as GroupNorm's chunks do), the second writes vec4 texels. On lavapipe
// a vec4 fetch or store costs about what a scalar one does.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X4);
INPUT(1, GAMMA4);
INPUT(2, BETA4);
OUTPUT4(3, Y);
layout(push_constant) uniform P { uint rows, c4, x_off4, y_off4, g_off4, b_off4; float eps; } p;  // in texels

void main() {
  GRID_LOOP(row, p.rows) {
    const uint base = p.x_off4 + row * p.c4;
    const float k = texelFetch(X4, int(base)).x;
    vec4 s1 = vec4(0.0), s2 = vec4(0.0);
    for (uint c = 0; c < p.c4; ++c) {
      const vec4 v = texelFetch(X4, int(base + c)) - k;
      s1 += v;
      s2 += v * v;
    }
    const float n = float(4 * p.c4);
    const float s = s1.x + s1.y + s1.z + s1.w, q = s2.x + s2.y + s2.z + s2.w;
    const float mean = k + s / n;
    // a sum of squares past fp32's range stays infinite (rstd 0), never inf - inf
    const float m2 = isinf(q) ? q : max(q - s * (s / n), 0.0);
    const float rstd = inversesqrt(m2 / n + p.eps);
    for (uint c = 0; c < p.c4; ++c) {
      const vec4 x = texelFetch(X4, int(base + c));
      const vec4 y = (x - mean) * rstd * texelFetch(GAMMA4, int(p.g_off4 + c)) + texelFetch(BETA4, int(p.b_off4 + c));
      STORE4(Y, p.y_off4 + row * p.c4 + c, y);
    }
  }
}
