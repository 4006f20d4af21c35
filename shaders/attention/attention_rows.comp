#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Kernels attention_rows (k and v as vec4 texels) and attention_rows_h8 (H8 1: fp16 k
// and v read 8 halves to an RGBA32UI texel, Dispatcher::window_packed8, so one
// fetch brings two texels' worth of a key or value row; offsets and strides of k
// and v then count packed texels and D is a multiple of 8).
// Multi-head attention for CPU devices (lavapipe), fused: the lanes of a SIMD vector
// are queries, so every key and value row is one address for all of them, and no
// lane needs another's data (lavapipe has no cheap cross-lane operation). Each
// invocation owns TQ consecutive queries of one head and keeps their scaled q rows
// and unnormalised outputs (2 * TQ * D floats) in registers and the stack; the keys
// stream in blocks of KB with an online softmax (running max and sum, fp32). The
// Nq x Nk scores are never written: through GEMMs they were written, rewritten by
// the softmax and read again, and lavapipe's storage-buffer stores are its slowest
// memory path. Every loop over the head dimension is unrolled (q and o indexed only by
// constants stay out of memory gathers), so the one counted loop is the key blocks':
// Nk / KB iterations, under lavapipe's 65535-iteration limit (attention.cpp checks).
// Q, K, V and the output are [batch, tokens, heads * D] with strides in vec4 texels,
// diffusers' layout; K and V may be shared by every sample (sample stride 0).
#include "common.glsl"
#ifndef H8
#define H8 0
#endif
layout(local_size_x = 64) in;
layout(constant_id = 0) const int D4 = 16;  // head dimension / 4
layout(constant_id = 1) const int TQ = 4;   // queries per invocation
layout(constant_id = 2) const int KB = 4;   // keys per online-softmax block
layout(constant_id = 3) const int ROW_LOOP = 0;  // 1: the queries' outputs written in a loop (common.glsl)
INPUT(0, Q4);
#if H8
layout(set = 0, binding = 1) uniform utextureBuffer K4;
layout(set = 0, binding = 2) uniform utextureBuffer V4;
// row[c], row[c + 1] = the 8 halves of packed texel i (c even)
#define FETCH_ROW(row, buf, base)                                                 \
  [[unroll]] for (int c = 0; c < D4; c += 2) {                                    \
    const uvec4 h_ = texelFetch(buf, (base) + c / 2);                             \
    row[c] = vec4(unpackHalf2x16(h_.x), unpackHalf2x16(h_.y));                    \
    row[c + 1] = vec4(unpackHalf2x16(h_.z), unpackHalf2x16(h_.w));                \
  }
#else
INPUT(1, K4);
INPUT(2, V4);
#define FETCH_ROW(row, buf, base) \
  [[unroll]] for (int c = 0; c < D4; ++c) row[c] = texelFetch(buf, (base) + c);
#endif
OUTPUT4(3, O);
layout(push_constant) uniform P {
  int Nq, Nk;
  int q_off, q_sb, q_sn;  // in texels, as every offset and stride here
  int k_off, k_sb, k_sn;
  int v_off, v_sb, v_sn;
  int o_off, o_sb, o_sn;
  float scale;
} p;

// The output of query i0 + t: outs and inv_l hold o and 1 / l, read with a constant t
// where the queries are unrolled (the copies then cost nothing) and a varying one in
// the loop that ROW_LOOP picks (common.glsl), so o itself is only indexed by constants.
vec4 outs[TQ][D4];
float inv_l[TQ];

void store_query(int t, int i0, int h, int b) {
  if (i0 + t >= p.Nq) return;
  const int ob = p.o_off + b * p.o_sb + (i0 + t) * p.o_sn + h * D4;
  [[unroll]] for (int c = 0; c < D4; ++c) STORE4(O, ob + c, outs[t][c] * inv_l[t]);
}

void main() {
  const int i0 = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * TQ;
  const int h = int(gl_WorkGroupID.y), b = int(gl_WorkGroupID.z);
  if (i0 >= p.Nq) return;

  vec4 q[TQ][D4], o[TQ][D4];
  float m[TQ], l[TQ];
  [[unroll]] for (int t = 0; t < TQ; ++t) {
    const int qb = p.q_off + b * p.q_sb + min(i0 + t, p.Nq - 1) * p.q_sn + h * D4;
    [[unroll]] for (int c = 0; c < D4; ++c) {
      q[t][c] = texelFetch(Q4, qb + c) * p.scale;
      o[t][c] = vec4(0.0);
    }
    m[t] = -3.402823466e38;
    l[t] = 0.0;
  }
  const int kb = p.k_off + b * p.k_sb + h * D4 / (H8 + 1), vb = p.v_off + b * p.v_sb + h * D4 / (H8 + 1);
  for (int j0 = 0; j0 < p.Nk; j0 += KB) {
    // the block's key rows (one address for every lane), then TQ x KB scores
    vec4 kt[KB][D4];
    [[unroll]] for (int jj = 0; jj < KB; ++jj) {
      const int j = min(j0 + jj, p.Nk - 1);
      FETCH_ROW(kt[jj], K4, kb + j * p.k_sn)
    }
    float s[TQ][KB];
    [[unroll]] for (int t = 0; t < TQ; ++t)
      [[unroll]] for (int jj = 0; jj < KB; ++jj) {
        float d = 0.0;
        [[unroll]] for (int c = 0; c < D4; ++c) d += dot(q[t][c], kt[jj][c]);
        s[t][jj] = j0 + jj < p.Nk ? d : -3.402823466e38;
      }
    // online softmax: what was summed so far is rescaled to the new running max
    float corr[TQ];
    [[unroll]] for (int t = 0; t < TQ; ++t) {
      float mx = m[t];
      [[unroll]] for (int jj = 0; jj < KB; ++jj) mx = max(mx, s[t][jj]);
      corr[t] = exp(m[t] - mx);
      l[t] *= corr[t];
      [[unroll]] for (int jj = 0; jj < KB; ++jj) {
        s[t][jj] = j0 + jj < p.Nk ? exp(s[t][jj] - mx) : 0.0;
        l[t] += s[t][jj];
      }
      m[t] = mx;
    }
    vec4 vt[KB][D4];
    [[unroll]] for (int jj = 0; jj < KB; ++jj) {
      const int j = min(j0 + jj, p.Nk - 1);
      FETCH_ROW(vt[jj], V4, vb + j * p.v_sn)
    }
    // the rescale in the same pass as the block's sums: o, which lives on the
    // stack, is read and written once a block
    [[unroll]] for (int t = 0; t < TQ; ++t)
      [[unroll]] for (int c = 0; c < D4; ++c) {
        vec4 acc = o[t][c] * corr[t];
        [[unroll]] for (int jj = 0; jj < KB; ++jj) acc = fma(vec4(s[t][jj]), vt[jj][c], acc);
        o[t][c] = acc;
      }
  }
  [[unroll]] for (int t = 0; t < TQ; ++t) {
    inv_l[t] = 1.0 / l[t];
    [[unroll]] for (int c = 0; c < D4; ++c) outs[t][c] = o[t][c];
  }
  EACH_ROW(t, TQ, store_query(t, i0, h, b));
}
