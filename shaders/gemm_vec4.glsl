// The body of gemm_vec4.comp (VEC4_OUT 0) and gemm_vec4_o4.comp (VEC4_OUT 1, C
// written as vec4 texels); see gemm_vec4.comp. With H8 1 (gemm_h8.comp,
// gemm_h8_o4.comp) A and B are fp16 read 8 halves to an RGBA32UI texel
// (Dispatcher::window_packed8), so each fetch brings 8 values instead of 4 and a
// step covers 8 k: twice the FMAs per fetch. Offsets and strides of A and B
// are then multiples of 8.
// The fast GEMM for operands with A contiguous along K and B contiguous along N
// (K and N multiples of 4), or with B transposed (NT = 1: B contiguous along K, as
// K in Q K^T): A and B are read as vec4 texels (RGBA views), each
// invocation accumulates a TM x 8 block of C in 2 * TM vec4 registers, and each step
// of 4 k issues all its TM + 8 fetches before its 16 * TM vec4 FMAs. No shared memory, no
// barriers: the kernel that reaches the texel-fetch limit on lavapipe (PERF-NOTES.md).
// Same epilogue and push constants as gemm.comp; strides are in scalars.
// GEGLU 1 (B transposed, or fp32 B along N; no residual, no K slices): C is
// h * gelu(g), with h = A B[:, n] + bias[n] and g = A B[:, N + n] + bias[N + n] (B has
// 2N columns, diffusers' GEGLU projection); an invocation then computes 4 columns
// of h and the same 4 of g and writes 4 columns of C.
#include "common.glsl"
#ifndef H8
#define H8 0
#endif
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 4) const int BIAS = 0;      // 0 none, 1 per column n, 2 per row m
layout(constant_id = 5) const int RESIDUAL = 0;
layout(constant_id = 6) const int NT = 0;        // 1: B(k, n) at n * b_sn + k
layout(constant_id = 7) const int TM = 8;        // rows of C per invocation (8 or 16)
layout(constant_id = 8) const int R4 = 0;        // 1: R bound as vec4 texels (VEC4_OUT only)
layout(constant_id = 9) const int GEGLU = 0;
layout(constant_id = 10) const int ROW_LOOP = 0;  // 1: the block's rows written in a loop (common.glsl)
#if H8
layout(set = 0, binding = 0) uniform utextureBuffer A4;
layout(set = 0, binding = 1) uniform utextureBuffer B4;
#define KT 8  // k per texel
#else
INPUT(0, A4);
INPUT(1, B4);
#define KT 4
#endif
INPUT(2, BIASV);
INPUT(3, R);
#if VEC4_OUT
OUTPUT4(4, C);  // C as vec4 texels: c_sn == 1, N, c_sm, c_sb and c_off multiples of 4
#else
OUTPUT(4, C);
#endif
layout(push_constant) uniform P {
  int M, N, K;
  int a_off, a_sb, a_sm, a_sk;
  int b_off, b_sb, b_sk, b_sn;
  int c_off, c_sb, c_sm, c_sn;
  int bias_off, r_off;
  float alpha, div;
} p;

// The epilogue, one row of the block at a time: sums holds acc, read with a constant
// row where the rows are unrolled (the copy then costs nothing) and a varying one in the
// row loop that ROW_LOOP picks (common.glsl). bias_n: the biases of the invocation's
// columns where one fetch serves every row (GEGLU: h's and g's; VEC4_OUT: 8 columns).
vec4 sums[TM][2];
vec4 bias_n[2] = vec4[2](vec4(0.0), vec4(0.0));

void store_row(int i, int m0, int n0, int b) {
  const int m = m0 + i;
  if (m >= p.M) return;
  if (GEGLU == 1) {
    const vec4 v = (sums[i][0] * p.alpha + bias_n[0]) * gelu4(sums[i][1] * p.alpha + bias_n[1]);
    const int c = b * p.c_sb + m * p.c_sm + n0 * p.c_sn;
#if VEC4_OUT
    STORE4(C, (p.c_off + c) >> 2, v);
#else
    [[unroll]] for (int j = 0; j < 4; ++j) {
      if (n0 + j < p.N) STORE(C, p.c_off + c + j * p.c_sn, v[j]);
    }
#endif
    return;
  }
#if VEC4_OUT
  // two vec4 stores a row (lavapipe: a vec4 store into a storage buffer costs less
  // than four scalar ones)
  [[unroll]] for (int h = 0; h < 2; ++h) {
    int n = n0 + 4 * h;
    if (n >= p.N) break;
    vec4 v = sums[i][h] * p.alpha;
    if (BIAS == 1) v += bias_n[h];
    if (BIAS == 2) v += LOAD(BIASV, p.bias_off + m);
    int c = b * p.c_sb + m * p.c_sm + n;
    if (RESIDUAL == 1 && R4 == 1) v = texelFetch(R, (p.r_off + c) >> 2) + v;
    if (RESIDUAL == 1 && R4 == 0)
      v = vec4(LOAD(R, p.r_off + c), LOAD(R, p.r_off + c + 1), LOAD(R, p.r_off + c + 2), LOAD(R, p.r_off + c + 3)) + v;
    STORE4(C, (p.c_off + c) >> 2, v / p.div);
  }
#else
  [[unroll]] for (int j = 0; j < 8; ++j) {
    int n = n0 + j;
    if (n >= p.N) break;
    float v = sums[i][j >> 2][j & 3] * p.alpha;
    if (BIAS == 1) v += LOAD(BIASV, p.bias_off + n);
    if (BIAS == 2) v += LOAD(BIASV, p.bias_off + m);
    int c = b * p.c_sb + m * p.c_sm + n * p.c_sn;
    if (RESIDUAL == 1) v = LOAD(R, p.r_off + c) + v;
    STORE(C, p.c_off + c, v / p.div);
  }
#endif
}

void main() {
  const int cols = GEGLU == 1 ? 4 : 8;  // columns of C an invocation writes
  const int n0 = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * cols;
  const int m0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * TM;
  const int b = int(gl_WorkGroupID.z);
  if (n0 >= p.N || m0 >= p.M) return;

  int arow[TM];
  [[unroll]] for (int i = 0; i < TM; ++i) arow[i] = (p.a_off + b * p.a_sb + min(m0 + i, p.M - 1) * p.a_sm) / KT;
  vec4 acc[TM][2];
  [[unroll]] for (int i = 0; i < TM; ++i) acc[i][0] = acc[i][1] = vec4(0.0);

  if (NT == 1) {
    // TM rows of A and 8 rows of B^T per texel step: TM + 8 fetches, 8 * TM dot products
    int brow[8];
    [[unroll]] for (int j = 0; j < 8; ++j) {
      // GEGLU: rows 0-3 of h's columns, rows 4-7 of the same columns of g
      const int n = GEGLU == 1 ? min(n0 + (j & 3), p.N - 1) + (j >> 2) * p.N : min(n0 + j, p.N - 1);
      brow[j] = (p.b_off + b * p.b_sb + n * p.b_sn) / KT;
    }
#if H8
    for (int k = 0; k < p.K; k += 8) {
      uvec4 a[TM], bt[8];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 3));
      [[unroll]] for (int j = 0; j < 8; ++j) bt[j] = texelFetch(B4, brow[j] + (k >> 3));
      vec4 blo[8], bhi[8];
      [[unroll]] for (int j = 0; j < 8; ++j) {
        blo[j] = vec4(unpackHalf2x16(bt[j].x), unpackHalf2x16(bt[j].y));
        bhi[j] = vec4(unpackHalf2x16(bt[j].z), unpackHalf2x16(bt[j].w));
      }
      [[unroll]] for (int i = 0; i < TM; ++i) {
        vec4 lo = vec4(unpackHalf2x16(a[i].x), unpackHalf2x16(a[i].y));
        vec4 hi = vec4(unpackHalf2x16(a[i].z), unpackHalf2x16(a[i].w));
        acc[i][0] += vec4(dot(lo, blo[0]) + dot(hi, bhi[0]), dot(lo, blo[1]) + dot(hi, bhi[1]),
                          dot(lo, blo[2]) + dot(hi, bhi[2]), dot(lo, blo[3]) + dot(hi, bhi[3]));
        acc[i][1] += vec4(dot(lo, blo[4]) + dot(hi, bhi[4]), dot(lo, blo[5]) + dot(hi, bhi[5]),
                          dot(lo, blo[6]) + dot(hi, bhi[6]), dot(lo, blo[7]) + dot(hi, bhi[7]));
      }
    }
#else
    for (int k = 0; k < p.K; k += 4) {
      vec4 a[TM], bt[8];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 2));
      [[unroll]] for (int j = 0; j < 8; ++j) bt[j] = texelFetch(B4, brow[j] + (k >> 2));
      [[unroll]] for (int i = 0; i < TM; ++i) {
        acc[i][0] += vec4(dot(a[i], bt[0]), dot(a[i], bt[1]), dot(a[i], bt[2]), dot(a[i], bt[3]));
        acc[i][1] += vec4(dot(a[i], bt[4]), dot(a[i], bt[5]), dot(a[i], bt[6]), dot(a[i], bt[7]));
      }
    }
#endif
  } else {
#if H8
    // B along N: one texel holds the 8 columns of this invocation (GEGLU: not
    // dispatched in this layout)
    const int bcol = (p.b_off + b * p.b_sb + n0) >> 3;
    const int bstep = p.b_sk >> 3;
    for (int k = 0; k < p.K; k += 8) {
      uvec4 a[TM], bt[8];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 3));
      [[unroll]] for (int kk = 0; kk < 8; ++kk) bt[kk] = texelFetch(B4, bcol + (k + kk) * bstep);
      vec4 b0[8], b1[8];
      [[unroll]] for (int kk = 0; kk < 8; ++kk) {
        b0[kk] = vec4(unpackHalf2x16(bt[kk].x), unpackHalf2x16(bt[kk].y));
        b1[kk] = vec4(unpackHalf2x16(bt[kk].z), unpackHalf2x16(bt[kk].w));
      }
      [[unroll]] for (int i = 0; i < TM; ++i) {
        vec2 av[4] = vec2[4](unpackHalf2x16(a[i].x), unpackHalf2x16(a[i].y), unpackHalf2x16(a[i].z),
                             unpackHalf2x16(a[i].w));
        [[unroll]] for (int kk = 0; kk < 8; ++kk) {
          float ak = av[kk >> 1][kk & 1];
          acc[i][0] = fma(vec4(ak), b0[kk], acc[i][0]);
          acc[i][1] = fma(vec4(ak), b1[kk], acc[i][1]);
        }
      }
    }
#else
    const int last4 = (p.N >> 2) - 1;
    const int bcol0 = ((p.b_off + b * p.b_sb) >> 2) + min(n0 >> 2, last4);
    const int bcol1 = ((p.b_off + b * p.b_sb) >> 2) + (GEGLU == 1 ? (p.N + n0) >> 2 : min((n0 >> 2) + 1, last4));
    const int bstep = p.b_sk >> 2;
    for (int k = 0; k < p.K; k += 4) {
      vec4 a[TM];
      vec4 b0[4], b1[4];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 2));
      [[unroll]] for (int kk = 0; kk < 4; ++kk) {
        b0[kk] = texelFetch(B4, bcol0 + (k + kk) * bstep);
        b1[kk] = texelFetch(B4, bcol1 + (k + kk) * bstep);
      }
      [[unroll]] for (int i = 0; i < TM; ++i) {
        [[unroll]] for (int kk = 0; kk < 4; ++kk) {
          acc[i][0] = fma(vec4(a[i][kk]), b0[kk], acc[i][0]);
          acc[i][1] = fma(vec4(a[i][kk]), b1[kk], acc[i][1]);
        }
      }
    }
#endif
  }

  // acc is only ever indexed by constants; the epilogue reads its copy (store_row)
  [[unroll]] for (int i = 0; i < TM; ++i) sums[i][0] = acc[i][0], sums[i][1] = acc[i][1];
  if (GEGLU == 1 && BIAS == 1) {
    // h's and g's biases of this invocation's 4 columns (as sums[i][0] and sums[i][1])
    [[unroll]] for (int h = 0; h < 2; ++h) {
      [[unroll]] for (int j = 0; j < 4; ++j) bias_n[h][j] = LOAD(BIASV, p.bias_off + min(n0 + j, p.N - 1) + h * p.N);
    }
  }
#if VEC4_OUT
  // the bias of this invocation's 8 columns, fetched once rather than once a row
  if (GEGLU == 0 && BIAS == 1) {
    [[unroll]] for (int h = 0; h < 2; ++h) {
      const int n = p.bias_off + n0 + 4 * h;
      if (n0 + 4 * h < p.N) bias_n[h] = vec4(LOAD(BIASV, n), LOAD(BIASV, n + 1), LOAD(BIASV, n + 2), LOAD(BIASV, n + 3));
    }
  }
#endif
  EACH_ROW(i, TM, store_row(i, m0, n0, b));
}
