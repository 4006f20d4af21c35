#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Multi-head scaled dot-product attention, flash style: each invocation owns one
// (query, head) row, streams the keys in blocks of KB with an online softmax
// (running max and sum, fp32), and never materialises the Nq x Nk scores.
// Q, K, V and the output are [batch, tokens, heads * D] with strides, the layout
// diffusers' to_q / to_k / to_v produce, so no head permutes are needed.
//
// Keys [k_begin, k_end) per dispatch. lavapipe ends every shader invocation's
// loops after 65535 iterations in all (gallivm's loop limiter, shared by all
// loops of a shader), so long key ranges run as a chain of dispatches: each
// continues the running state (max, sum, unnormalised output: D + 2 floats per
// row, state layout [batch, Nq, heads, D + 2]) from S unless FIRST, and the LAST
// writes the normalised output instead of the state.
#include "common.glsl"
layout(local_size_x = 64) in;
layout(constant_id = 0) const int D = 64;
layout(constant_id = 1) const int KB = 16;
INPUT(0, Q);
INPUT(1, K);
INPUT(2, V);
INPUT(3, S);
OUTPUT(4, O);
layout(push_constant) uniform P {
  int Nq, Nk, H;
  int q_off, q_sb, q_sn;
  int k_off, k_sb, k_sn;
  int v_off, v_sb, v_sn;
  int o_off, o_sb, o_sn;
  float scale;
  int k_begin, k_end, first, last, s_off;
} p;

void main() {
  const int i = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x);
  const int h = int(gl_WorkGroupID.y);
  const int b = int(gl_WorkGroupID.z);
  if (i >= p.Nq) return;

  float q[D];
  float acc[D];
  const int qbase = p.q_off + b * p.q_sb + i * p.q_sn + h * D;
  const int row = ((b * p.Nq + i) * p.H + h) * (D + 2);
  float m = -3.402823466e38;
  float l = 0.0;
  for (int c = 0; c < D; ++c) q[c] = LOAD(Q, qbase + c) * p.scale;
  if (p.first == 1) {
    for (int c = 0; c < D; ++c) acc[c] = 0.0;
  } else {
    for (int c = 0; c < D; ++c) acc[c] = LOAD(S, p.s_off + row + c);
    m = LOAD(S, p.s_off + row + D);
    l = LOAD(S, p.s_off + row + D + 1);
  }
  const int kbase = p.k_off + b * p.k_sb + h * D;
  const int vbase = p.v_off + b * p.v_sb + h * D;
  for (int j0 = p.k_begin; j0 < p.k_end; j0 += KB) {
    float s[KB];
    float block_max = -3.402823466e38;
    [[unroll]] for (int jj = 0; jj < KB; ++jj) {
      int j = min(j0 + jj, p.k_end - 1);
      float d = 0.0;
      for (int c = 0; c < D; ++c) d = fma(q[c], LOAD(K, kbase + j * p.k_sn + c), d);
      s[jj] = d;
      if (j0 + jj < p.k_end) block_max = max(block_max, d);
    }
    float m_new = max(m, block_max);
    float correction = exp(m - m_new);
    l *= correction;
    for (int c = 0; c < D; ++c) acc[c] *= correction;
    [[unroll]] for (int jj = 0; jj < KB; ++jj) {
      if (j0 + jj >= p.k_end) break;
      int j = j0 + jj;
      float w = exp(s[jj] - m_new);
      l += w;
      for (int c = 0; c < D; ++c) acc[c] = fma(w, LOAD(V, vbase + j * p.v_sn + c), acc[c]);
    }
    m = m_new;
  }
  if (p.last == 1) {
    const int obase = p.o_off + b * p.o_sb + i * p.o_sn + h * D;
    float inv = 1.0 / l;
    for (int c = 0; c < D; ++c) STORE(O, obase + c, acc[c] * inv);
  } else {
    for (int c = 0; c < D; ++c) STORE(O, p.o_off + row + c, acc[c]);
    STORE(O, p.o_off + row + D, m);
    STORE(O, p.o_off + row + D + 1, l);
  }
}
