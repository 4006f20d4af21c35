#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// C[b](m, n) = (alpha * sum_k A[b](m, k) B[b](k, n) + bias + residual[b](m, n)) / div
// Every operand is addressed by strides, so transposed and permuted views (linear
// layers over NCHW activations, 1x1 convolutions) need no copies. Each invocation
// computes a TM x TN block in registers; no shared memory (fast on CPU devices,
// where texel fetches are vector gathers and shared memory is not faster).
// GEGLU 1: C(m, n) = h * gelu(g), h = (A B)(m, n) + bias[n], g = (A B)(m, N + n) + bias[N + n]
// (B has 2N columns); an invocation's first TN / 2 accumulator columns hold h and the
// others g of the same TN / 2 columns of C. No residual.
#include "common.glsl"
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const int TM = 4;
layout(constant_id = 3) const int TN = 4;
layout(constant_id = 4) const int BIAS = 0;      // 0 none, 1 per column n, 2 per row m
layout(constant_id = 5) const int RESIDUAL = 0;  // 1: add residual (laid out as C)
layout(constant_id = 6) const int GEGLU = 0;
INPUT(0, A);
INPUT(1, B);
INPUT(2, BIASV);
INPUT(3, R);
OUTPUT(4, C);
layout(push_constant) uniform P {
  int M, N, K;
  int a_off, a_sb, a_sm, a_sk;
  int b_off, b_sb, b_sk, b_sn;
  int c_off, c_sb, c_sm, c_sn;
  int bias_off, r_off;
  float alpha, div;
} p;

void main() {
  const int cols = GEGLU == 1 ? TN / 2 : TN;  // columns of C an invocation writes
  const int n0 = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * cols;
  const int m0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * TM;
  const int b = int(gl_WorkGroupID.z);
  if (n0 >= p.N || m0 >= p.M) return;

  int arow[TM];
  int bcol[TN];
  [[unroll]] for (int i = 0; i < TM; ++i) arow[i] = p.a_off + b * p.a_sb + min(m0 + i, p.M - 1) * p.a_sm;
  [[unroll]] for (int j = 0; j < TN; ++j) {
    const int n = GEGLU == 1 ? min(n0 + j % cols, p.N - 1) + (j / cols) * p.N : min(n0 + j, p.N - 1);
    bcol[j] = p.b_off + b * p.b_sb + n * p.b_sn;
  }

  float acc[TM][TN];
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int j = 0; j < TN; ++j) acc[i][j] = 0.0;

  for (int k = 0; k < p.K; ++k) {
    float av[TM];
    float bv[TN];
    // all fetches of a step before its FMAs
    [[unroll]] for (int i = 0; i < TM; ++i) av[i] = LOAD(A, arow[i] + k * p.a_sk);
    [[unroll]] for (int j = 0; j < TN; ++j) bv[j] = LOAD(B, bcol[j] + k * p.b_sk);
    [[unroll]] for (int i = 0; i < TM; ++i)
      [[unroll]] for (int j = 0; j < TN; ++j) acc[i][j] = fma(av[i], bv[j], acc[i][j]);
  }

  if (GEGLU == 1) {
    [[unroll]] for (int i = 0; i < TM; ++i) {
      int m = m0 + i;
      if (m >= p.M) break;
      [[unroll]] for (int j = 0; j < cols; ++j) {
        int n = n0 + j;
        if (n >= p.N) break;
        float h = acc[i][j] * p.alpha, g = acc[i][cols + j] * p.alpha;
        if (BIAS == 1) h += LOAD(BIASV, p.bias_off + n), g += LOAD(BIASV, p.bias_off + p.N + n);
        STORE(C, p.c_off + b * p.c_sb + m * p.c_sm + n * p.c_sn, h * gelu(g));
      }
    }
    return;
  }
  [[unroll]] for (int i = 0; i < TM; ++i) {
    int m = m0 + i;
    if (m >= p.M) break;
    [[unroll]] for (int j = 0; j < TN; ++j) {
      int n = n0 + j;
      if (n >= p.N) break;
      float v = acc[i][j] * p.alpha;
      if (BIAS == 1) v += LOAD(BIASV, p.bias_off + n);
      if (BIAS == 2) v += LOAD(BIASV, p.bias_off + m);
      int c = b * p.c_sb + m * p.c_sm + n * p.c_sn;
      if (RESIDUAL == 1) v = LOAD(R, p.r_off + c) + v;
      STORE(C, p.c_off + c, v / p.div);
    }
  }
}
