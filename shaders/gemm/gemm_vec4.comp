#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Kernels gemm_vec4, gemm_vec4_o4 (VEC4_OUT 1: C written as vec4 texels), gemm_h8
// and gemm_h8_o4 (shaders/variants.cmake). With H8 1 A and B are fp16 read 8 halves to an RGBA32UI texel
// (Dispatcher::window_packed8), so each fetch brings 8 values instead of 4 and a
// step covers 8 k: twice the FMAs per fetch. Offsets and strides of A and B
// are then multiples of 8.
// The fast GEMM for operands with A contiguous along K and B contiguous along N
// (K and N multiples of 4), or with B transposed (NT = 1: B contiguous along K, as
// K in Q K^T): A and B are read as vec4 texels (RGBA views), each
// invocation accumulates a TM x 4 * NC4 block of C in NC4 * TM vec4 registers, and each
// step of 4 k issues all its TM + 4 * NC4 fetches before its 4 * NC4 * TM vec4 FMAs. No
// shared memory, no barriers: the kernel that reaches the texel-fetch limit on lavapipe
// (docs/lavapipe-kernels.md). Each texel fetch there is a call of about 40 instructions (a load
// per lane, then a transpose), so larger blocks, more FMAs a fetch, run faster, and
// compile slower (gemm.cpp picks).
// Same epilogue and push constants as gemm.comp; strides are in scalars.
// GEGLU 1 (B transposed, or fp32 B along N; no residual, no K slices): C is
// h * gelu(g), with h = A B[:, n] + bias[n] and g = A B[:, N + n] + bias[N + n] (B has
// 2N columns, diffusers' GEGLU projection); an invocation then computes 2 * NC4 columns
// of h and the same ones of g and writes 2 * NC4 columns of C.
#include "common.glsl"
#ifndef H8
#define H8 0
#endif
#ifndef VEC4_OUT
#define VEC4_OUT 0
#endif
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 4) const int BIAS = 0;      // 0 none, 1 per column n, 2 per row m
layout(constant_id = 5) const int RESIDUAL = 0;
layout(constant_id = 6) const int NT = 0;        // 1: B(k, n) at n * b_sn + k
layout(constant_id = 7) const int TM = 8;        // rows of C per invocation (8, 16 or 32)
layout(constant_id = 8) const int R4 = 0;        // 1: R bound as vec4 texels (VEC4_OUT only)
layout(constant_id = 9) const int GEGLU = 0;
layout(constant_id = 10) const int ROW_LOOP = 0;  // 1: the block's rows written in a loop (common.glsl)
layout(constant_id = 11) const int NC4 = 2;      // columns of C per invocation, in fours (2 or 4)
const int HALF = NC4 / 2;  // GEGLU: acc[i][0 .. HALF - 1] hold h, acc[i][HALF ..] g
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
// columns where one fetch serves every row (GEGLU: h's and g's; VEC4_OUT: all of them).
vec4 sums[TM][NC4];
vec4 bias_n[NC4];

void store_row(int i, int m0, int n0, int b) {
  const int m = m0 + i;
  if (m >= p.M) return;
  if (GEGLU == 1) {
    [[unroll]] for (int h = 0; h < HALF; ++h) {
      const int n = n0 + 4 * h;
      if (n >= p.N) break;
      const vec4 v = (sums[i][h] * p.alpha + bias_n[h]) * gelu4(sums[i][HALF + h] * p.alpha + bias_n[HALF + h]);
      const int c = b * p.c_sb + m * p.c_sm + n * p.c_sn;
#if VEC4_OUT
      STORE4(C, (p.c_off + c) >> 2, v);
#else
      [[unroll]] for (int j = 0; j < 4; ++j) {
        if (n + j < p.N) STORE(C, p.c_off + c + j * p.c_sn, v[j]);
      }
#endif
    }
    return;
  }
#if VEC4_OUT
  // two vec4 stores a row (lavapipe: a vec4 store into a storage buffer costs less
  // than four scalar ones)
  [[unroll]] for (int h = 0; h < NC4; ++h) {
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
  [[unroll]] for (int j = 0; j < 4 * NC4; ++j) {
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
  const int cols = GEGLU == 1 ? 2 * NC4 : 4 * NC4;  // columns of C an invocation writes
  const int n0 = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * cols;
  const int m0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * TM;
  const int b = int(gl_WorkGroupID.z);
  if (n0 >= p.N || m0 >= p.M) return;

  int arow[TM];
  [[unroll]] for (int i = 0; i < TM; ++i) arow[i] = (p.a_off + b * p.a_sb + min(m0 + i, p.M - 1) * p.a_sm) / KT;
  vec4 acc[TM][NC4];
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int h = 0; h < NC4; ++h) acc[i][h] = vec4(0.0);

  if (NT == 1) {
    // TM rows of A and 4 * NC4 rows of B^T per texel step: TM + 4 * NC4 fetches,
    // 4 * NC4 * TM dot products
    int brow[4 * NC4];
    [[unroll]] for (int j = 0; j < 4 * NC4; ++j) {
      // GEGLU: rows 0 .. 4 * HALF - 1 of h's columns, then the same columns of g
      const int jh = j % (4 * HALF);
      const int n = GEGLU == 1 ? min(n0 + jh, p.N - 1) + (j / (4 * HALF)) * p.N : min(n0 + j, p.N - 1);
      brow[j] = (p.b_off + b * p.b_sb + n * p.b_sn) / KT;
    }
#if H8
    for (int k = 0; k < p.K; k += 8) {
      uvec4 a[TM], bt[4 * NC4];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 3));
      [[unroll]] for (int j = 0; j < 4 * NC4; ++j) bt[j] = texelFetch(B4, brow[j] + (k >> 3));
      vec4 blo[4 * NC4], bhi[4 * NC4];
      [[unroll]] for (int j = 0; j < 4 * NC4; ++j) {
        blo[j] = vec4(unpackHalf2x16(bt[j].x), unpackHalf2x16(bt[j].y));
        bhi[j] = vec4(unpackHalf2x16(bt[j].z), unpackHalf2x16(bt[j].w));
      }
      [[unroll]] for (int i = 0; i < TM; ++i) {
        vec4 lo = vec4(unpackHalf2x16(a[i].x), unpackHalf2x16(a[i].y));
        vec4 hi = vec4(unpackHalf2x16(a[i].z), unpackHalf2x16(a[i].w));
        [[unroll]] for (int h = 0; h < NC4; ++h) {
          const int j = 4 * h;
          acc[i][h] += vec4(dot(lo, blo[j]) + dot(hi, bhi[j]), dot(lo, blo[j + 1]) + dot(hi, bhi[j + 1]),
                            dot(lo, blo[j + 2]) + dot(hi, bhi[j + 2]), dot(lo, blo[j + 3]) + dot(hi, bhi[j + 3]));
        }
      }
    }
#else
    for (int k = 0; k < p.K; k += 4) {
      vec4 a[TM], bt[4 * NC4];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 2));
      [[unroll]] for (int j = 0; j < 4 * NC4; ++j) bt[j] = texelFetch(B4, brow[j] + (k >> 2));
      [[unroll]] for (int i = 0; i < TM; ++i)
        [[unroll]] for (int h = 0; h < NC4; ++h) {
          const int j = 4 * h;
          acc[i][h] += vec4(dot(a[i], bt[j]), dot(a[i], bt[j + 1]), dot(a[i], bt[j + 2]), dot(a[i], bt[j + 3]));
        }
    }
#endif
  } else {
#if H8
    // B along N: a texel holds 8 columns, NC4 / 2 of them this invocation's (GEGLU:
    // not dispatched in this layout)
    const int last8 = (p.N >> 3) - 1;
    int bcol[HALF];
    [[unroll]] for (int t = 0; t < HALF; ++t) bcol[t] = ((p.b_off + b * p.b_sb) >> 3) + min((n0 >> 3) + t, last8);
    const int bstep = p.b_sk >> 3;
    for (int k = 0; k < p.K; k += 8) {
      uvec4 a[TM], bt[8][HALF];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 3));
      [[unroll]] for (int kk = 0; kk < 8; ++kk)
        [[unroll]] for (int t = 0; t < HALF; ++t) bt[kk][t] = texelFetch(B4, bcol[t] + (k + kk) * bstep);
      vec4 bv[8][NC4];
      [[unroll]] for (int kk = 0; kk < 8; ++kk)
        [[unroll]] for (int t = 0; t < HALF; ++t) {
          bv[kk][2 * t] = vec4(unpackHalf2x16(bt[kk][t].x), unpackHalf2x16(bt[kk][t].y));
          bv[kk][2 * t + 1] = vec4(unpackHalf2x16(bt[kk][t].z), unpackHalf2x16(bt[kk][t].w));
        }
      [[unroll]] for (int i = 0; i < TM; ++i) {
        vec2 av[4] = vec2[4](unpackHalf2x16(a[i].x), unpackHalf2x16(a[i].y), unpackHalf2x16(a[i].z),
                             unpackHalf2x16(a[i].w));
        [[unroll]] for (int kk = 0; kk < 8; ++kk) {
          float ak = av[kk >> 1][kk & 1];
          [[unroll]] for (int h = 0; h < NC4; ++h) acc[i][h] = fma(vec4(ak), bv[kk][h], acc[i][h]);
        }
      }
    }
#else
    const int last4 = (p.N >> 2) - 1;
    int bcol[NC4];
    [[unroll]] for (int h = 0; h < NC4; ++h) {
      // GEGLU: h's columns, then the same ones of g, N columns on
      const int q = min((n0 >> 2) + (GEGLU == 1 ? h % HALF : h), last4);
      bcol[h] = ((p.b_off + b * p.b_sb) >> 2) + q + (GEGLU == 1 ? (h / HALF) * (p.N >> 2) : 0);
    }
    const int bstep = p.b_sk >> 2;
    for (int k = 0; k < p.K; k += 4) {
      vec4 a[TM];
      vec4 bv[4][NC4];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(A4, arow[i] + (k >> 2));
      [[unroll]] for (int kk = 0; kk < 4; ++kk)
        [[unroll]] for (int h = 0; h < NC4; ++h) bv[kk][h] = texelFetch(B4, bcol[h] + (k + kk) * bstep);
      [[unroll]] for (int i = 0; i < TM; ++i) {
        [[unroll]] for (int kk = 0; kk < 4; ++kk)
          [[unroll]] for (int h = 0; h < NC4; ++h) acc[i][h] = fma(vec4(a[i][kk]), bv[kk][h], acc[i][h]);
      }
    }
#endif
  }

  // acc is only ever indexed by constants; the epilogue reads its copy (store_row)
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int h = 0; h < NC4; ++h) sums[i][h] = acc[i][h];
  [[unroll]] for (int h = 0; h < NC4; ++h) bias_n[h] = vec4(0.0);
  if (GEGLU == 1 && BIAS == 1) {
    // h's and g's biases of this invocation's columns (as sums[i][h] and sums[i][HALF + h])
    [[unroll]] for (int h = 0; h < NC4; ++h) {
      [[unroll]] for (int j = 0; j < 4; ++j)
        bias_n[h][j] = LOAD(BIASV, p.bias_off + min(n0 + 4 * (h % HALF) + j, p.N - 1) + (h / HALF) * p.N);
    }
  }
#if VEC4_OUT
  // the bias of this invocation's columns, fetched once rather than once a row
  if (GEGLU == 0 && BIAS == 1) {
    [[unroll]] for (int h = 0; h < NC4; ++h) {
      const int n = p.bias_off + n0 + 4 * h;
      if (n0 + 4 * h < p.N) bias_n[h] = vec4(LOAD(BIASV, n), LOAD(BIASV, n + 1), LOAD(BIASV, n + 2), LOAD(BIASV, n + 3));
    }
  }
#endif
  EACH_ROW(i, TM, store_row(i, m0, n0, b));
}
