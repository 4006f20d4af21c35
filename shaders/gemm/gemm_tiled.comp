#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// GEMM for GPUs: 64 x 64 output tiles per 16 x 16 workgroup, K in steps of 16
// staged through shared memory (coalesced loads, zero-filled at the edges), each
// invocation accumulating a 4 x 4 block in registers. Operands by strides, as in
// gemm.comp, with the same epilogue and push constants.
// GEGLU 1 (as in gemm.comp: C = h * gelu(g), B with 2N columns): a tile is 32
// columns of C, and an invocation's 4 accumulator columns are h and g of 2 of them.
#include "common.glsl"
layout(local_size_x = 16, local_size_y = 16) in;
layout(constant_id = 0) const int BIAS = 0;      // 0 none, 1 per column n, 2 per row m
layout(constant_id = 1) const int RESIDUAL = 0;
layout(constant_id = 2) const int GEGLU = 0;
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

shared float As[16][65];
shared float Bs[16][65];

void main() {
  const int tx = int(gl_LocalInvocationID.x), ty = int(gl_LocalInvocationID.y);
  const int tid = ty * 16 + tx;
  const int n_base = int(gl_WorkGroupID.x) * (GEGLU == 1 ? 32 : 64), m_base = int(gl_WorkGroupID.y) * 64;
  const int b = int(gl_WorkGroupID.z);
  const int a_base = p.a_off + b * p.a_sb, b_base = p.b_off + b * p.b_sb;

  float acc[4][4];
  [[unroll]] for (int i = 0; i < 4; ++i)
    [[unroll]] for (int j = 0; j < 4; ++j) acc[i][j] = 0.0;

  for (int k0 = 0; k0 < p.K; k0 += 16) {
    [[unroll]] for (int r = 0; r < 4; ++r) {
      int e = tid + r * 256;
      int mm = e >> 4, ka = e & 15;  // A tile: 64 rows x 16 k, k fastest
      int m = m_base + mm, k = k0 + ka;
      As[ka][mm] = (m < p.M && k < p.K) ? LOAD(A, a_base + m * p.a_sm + k * p.a_sk) : 0.0;
      int kb = e >> 6, nn = e & 63;  // B tile: 16 k x 64 columns, n fastest
      // GEGLU: tile column nn is h (nn & 2 == 0) or g of column (nn >> 2) * 2 + (nn & 1)
      int n = GEGLU == 1 ? n_base + (nn >> 2) * 2 + (nn & 1) : n_base + nn;
      const int bn = GEGLU == 1 ? n + ((nn >> 1) & 1) * p.N : n;
      k = k0 + kb;
      Bs[kb][nn] = (n < p.N && k < p.K) ? LOAD(B, b_base + k * p.b_sk + bn * p.b_sn) : 0.0;
    }
    barrier();
    [[unroll]] for (int kk = 0; kk < 16; ++kk) {
      float av[4], bv[4];
      [[unroll]] for (int i = 0; i < 4; ++i) av[i] = As[kk][ty * 4 + i];
      [[unroll]] for (int j = 0; j < 4; ++j) bv[j] = Bs[kk][tx * 4 + j];
      [[unroll]] for (int i = 0; i < 4; ++i)
        [[unroll]] for (int j = 0; j < 4; ++j) acc[i][j] = fma(av[i], bv[j], acc[i][j]);
    }
    barrier();
  }

  if (GEGLU == 1) {
    for (int i = 0; i < 4; ++i) {
      int m = m_base + ty * 4 + i;
      if (m >= p.M) break;
      for (int j = 0; j < 2; ++j) {
        int n = n_base + tx * 2 + j;
        if (n >= p.N) break;
        float h = acc[i][j] * p.alpha, g = acc[i][j + 2] * p.alpha;
        if (BIAS == 1) h += LOAD(BIASV, p.bias_off + n), g += LOAD(BIASV, p.bias_off + p.N + n);
        STORE(C, p.c_off + b * p.c_sb + m * p.c_sm + n * p.c_sn, h * gelu(g));
      }
    }
    return;
  }
  for (int i = 0; i < 4; ++i) {
    int m = m_base + ty * 4 + i;
    if (m >= p.M) break;
    for (int j = 0; j < 4; ++j) {
      int n = n_base + tx * 4 + j;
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
