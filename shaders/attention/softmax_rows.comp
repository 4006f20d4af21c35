#version 450
#extension GL_GOOGLE_include_directive : require
// Softmax over rows of N4 * 4 contiguous fp32 scores, in place (the input and the
// output bind the same rows): one invocation per row, three passes of vec4 fetches
// (row max, sum of exponentials, normalised write, as vec4 stores). Used by attention computed
// through GEMMs (engine/ops/attention.cpp); 3 * N4 stays under lavapipe's loop limit.
#include "common.glsl"
layout(local_size_x = 64) in;
INPUT(0, X4);
OUTPUT4(1, Y);
layout(push_constant) uniform P {
  int rows, n4;
  int x_off4, y_off4;
} p;

void main() {
  const int r = int((gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x) * gl_WorkGroupSize.x +
                    gl_LocalInvocationID.x);
  if (r >= p.rows) return;
  const int base = p.x_off4 + r * p.n4;
  vec4 mx = vec4(-3.402823466e38);
  for (int t = 0; t < p.n4; ++t) mx = max(mx, texelFetch(X4, base + t));
  const float m = max(max(mx.x, mx.y), max(mx.z, mx.w));
  vec4 sum = vec4(0.0);
  for (int t = 0; t < p.n4; ++t) sum += exp(texelFetch(X4, base + t) - m);
  const float inv = 1.0 / (sum.x + sum.y + sum.z + sum.w);
  const int o = p.y_off4 + r * p.n4;
  for (int t = 0; t < p.n4; ++t) STORE4(Y, o + t, exp(texelFetch(X4, base + t) - m) * inv);
}
