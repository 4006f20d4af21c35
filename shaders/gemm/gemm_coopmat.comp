#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_cooperative_matrix : require
#extension GL_KHR_memory_scope_semantics : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
// GEMM on matrix units (VK_KHR_cooperative_matrix): C = alpha * A B, fp16 operands
// and fp32 sums, with gemm_tiled.comp's operands by strides, push constants and
// epilogue (bias, residual, scale, GEGLU). CONV 1 (conv_coopmat): B is the implicit
// im2col matrix of a convolution's input (conv_operand), so a convolution of any
// kernel, stride and padding is this GEMM with A its weights [Co, Ci KH KW].
//
// A workgroup computes a BM x BN tile of C, staged a BK-deep slice of A and B at a
// time in shared memory (fp16, zero outside the matrices, so edges are exact). The
// tile is SG_M x SG_N slots, each TM x TN matrix-unit fragments of MM x MN, and a
// subgroup takes one slot. The host sizes the workgroup for SG_M * SG_N subgroups of
// the size it expects; where the driver's subgroups are larger, the subgroups take
// the slots in turn (a pass each), and where smaller, the spare ones only help
// stage. So the result never depends on the subgroup size.
#include "common.glsl"
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const uint MM = 16;  // the matrix units' shape (kernel_matrix_shape)
layout(constant_id = 2) const uint MN = 16;
layout(constant_id = 3) const uint MK = 16;
layout(constant_id = 4) const uint SG_M = 2;  // slots of the tile
layout(constant_id = 5) const uint SG_N = 2;
layout(constant_id = 6) const uint TM = 2;  // fragments of a slot
layout(constant_id = 7) const uint TN = 2;
layout(constant_id = 8) const uint KSTEPS = 2;  // MK-deep steps of one staged slice
layout(constant_id = 9) const int BIAS = 0;     // 0 none, 1 per column n, 2 per row m
layout(constant_id = 10) const int RESIDUAL = 0;
layout(constant_id = 11) const int GEGLU = 0;  // B has 2N columns; C = h * gelu(g) (gemm.comp)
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
#if CONV
  int Ci, H, W, OW, sy, sx, py, px;  // the input's shape, and the convolution's
#endif
} p;
#if CONV
layout(constant_id = 12) const int KH = 3;
layout(constant_id = 13) const int KW = 3;
// B(k, n) of the implicit im2col matrix: input channel k / (KH KW) at tap k % (KH KW)
// for output pixel n, zero in the padding.
float conv_operand(int b, int k, int n) {
  const int ci = k / (KH * KW), t = k % (KH * KW);
  const int iy = (n / p.OW) * p.sy - p.py + t / KW, ix = (n % p.OW) * p.sx - p.px + t % KW;
  if (iy < 0 || iy >= p.H || ix < 0 || ix >= p.W) return 0.0;
  return LOAD(B, p.b_off + b * p.b_sb + (ci * p.H + iy) * p.W + ix);
}
#endif

const uint BM = SG_M * TM * MM, BN = SG_N * TN * MN, BK = KSTEPS * MK;
const uint PAD = 8;  // halves: rows of 16-byte multiples, and fewer bank conflicts
const uint A_STRIDE = BK + PAD, B_STRIDE = BN + PAD;
const uint SLOTS = SG_M * SG_N;
const uint SLOT_COLS = TN * MN, SLOT_ELEMS = TM * MM * SLOT_COLS;
shared float16_t As[BM * A_STRIDE];
shared float16_t Bs[BK * B_STRIDE];
shared float Cs[SLOTS * SLOT_ELEMS];  // the slots' sums on their way out

// Column c of the staged B tile: the column of C it feeds, and the column of B it
// reads (GEGLU: the first half of a slot's fragments are h, the second their g).
ivec2 b_column(uint c, int n_base) {
  if (GEGLU == 0) return ivec2(n_base + int(c));
  const uint half_tn = TN / 2, per_slot = TN * MN;
  const uint j = (c % per_slot) / MN;
  const int n = n_base + int((c / per_slot) * half_tn * MN + (j % half_tn) * MN + c % MN);
  return ivec2(n, j >= half_tn ? n + p.N : n);
}

float epilogue(float v, int m, int n, int c) {
  v *= p.alpha;
  if (BIAS == 1) v += LOAD(BIASV, p.bias_off + n);
  if (BIAS == 2) v += LOAD(BIASV, p.bias_off + m);
  if (RESIDUAL == 1) v = LOAD(R, p.r_off + c) + v;
  return v / p.div;
}

void main() {
  const uint lid = gl_LocalInvocationIndex, wg = gl_WorkGroupSize.x;
  const int tile_n = int(GEGLU == 1 ? BN / 2 : BN);
  const int n_base = int(gl_WorkGroupID.x) * tile_n, m_base = int(gl_WorkGroupID.y) * int(BM);
  const int b = int(gl_WorkGroupID.z);
  const int a_base = p.a_off + b * p.a_sb, b_base = p.b_off + b * p.b_sb;

  for (uint pass = 0; pass < SLOTS; pass += gl_NumSubgroups) {
    const uint slot = pass + gl_SubgroupID;
    const bool working = slot < SLOTS;  // uniform over the subgroup
    const uint sm = slot / SG_N, sn = slot % SG_N;
    coopmat<float, gl_ScopeSubgroup, MM, MN, gl_MatrixUseAccumulator> acc[TM][TN];
    [[unroll]] for (uint i = 0; i < TM; ++i)
      [[unroll]] for (uint j = 0; j < TN; ++j)
        acc[i][j] = coopmat<float, gl_ScopeSubgroup, MM, MN, gl_MatrixUseAccumulator>(0.0);

    for (int k0 = 0; k0 < p.K; k0 += int(BK)) {
      barrier();  // the previous slice is consumed
      for (uint e = lid; e < BM * BK; e += wg) {
        const uint r = e / BK, kk = e % BK;
        const int m = m_base + int(r), k = k0 + int(kk);
        As[r * A_STRIDE + kk] = float16_t(m < p.M && k < p.K ? LOAD(A, a_base + m * p.a_sm + k * p.a_sk) : 0.0);
      }
      for (uint e = lid; e < BK * BN; e += wg) {
        const uint kk = e / BN, c = e % BN;
        const ivec2 n = b_column(c, n_base);
        const int k = k0 + int(kk);
#if CONV
        const float v = n.x < p.N && k < p.K ? conv_operand(b, k, n.x) : 0.0;
#else
        const float v = n.x < p.N && k < p.K ? LOAD(B, b_base + k * p.b_sk + n.y * p.b_sn) : 0.0;
#endif
        Bs[kk * B_STRIDE + c] = float16_t(v);
      }
      barrier();
      if (working) {
        [[unroll]] for (uint ks = 0; ks < KSTEPS; ++ks) {
          coopmat<float16_t, gl_ScopeSubgroup, MM, MK, gl_MatrixUseA> fa[TM];
          coopmat<float16_t, gl_ScopeSubgroup, MK, MN, gl_MatrixUseB> fb[TN];
          [[unroll]] for (uint i = 0; i < TM; ++i)
            coopMatLoad(fa[i], As, ((sm * TM + i) * MM) * A_STRIDE + ks * MK, A_STRIDE,
                        gl_CooperativeMatrixLayoutRowMajor);
          [[unroll]] for (uint j = 0; j < TN; ++j)
            coopMatLoad(fb[j], Bs, (ks * MK) * B_STRIDE + (sn * TN + j) * MN, B_STRIDE,
                        gl_CooperativeMatrixLayoutRowMajor);
          [[unroll]] for (uint i = 0; i < TM; ++i)
            [[unroll]] for (uint j = 0; j < TN; ++j) acc[i][j] = coopMatMulAdd(fa[i], fb[j], acc[i][j]);
        }
      }
    }

    // the slots' sums through shared memory, where any invocation can reach any
    // element for the bounds-checked epilogue
    const uint region = gl_SubgroupID * SLOT_ELEMS;
    if (working)
      [[unroll]] for (uint i = 0; i < TM; ++i)
        [[unroll]] for (uint j = 0; j < TN; ++j)
          coopMatStore(acc[i][j], Cs, region + (i * MM) * SLOT_COLS + j * MN, SLOT_COLS,
                       gl_CooperativeMatrixLayoutRowMajor);
    barrier();
    const uint slots_now = min(gl_NumSubgroups, SLOTS - pass), out_cols = GEGLU == 1 ? SLOT_COLS / 2 : SLOT_COLS;
    for (uint e = lid; e < slots_now * TM * MM * out_cols; e += wg) {
      const uint s_now = e / (TM * MM * out_cols), within = e % (TM * MM * out_cols);
      const uint r = within / out_cols, col = within % out_cols, at = s_now * SLOT_ELEMS + r * SLOT_COLS;
      const uint s_all = pass + s_now, sm_e = s_all / SG_N, sn_e = s_all % SG_N;
      const int m = m_base + int(sm_e * TM * MM + r), n = n_base + int(sn_e * out_cols + col);
      if (m >= p.M || n >= p.N) continue;
      const int c = b * p.c_sb + m * p.c_sm + n * p.c_sn;
      if (GEGLU == 1) {
        // a slot's first TN / 2 fragments hold h, the others g of the same columns
        float h = Cs[at + col] * p.alpha, g = Cs[at + col + out_cols] * p.alpha;
        if (BIAS == 1) h += LOAD(BIASV, p.bias_off + n), g += LOAD(BIASV, p.bias_off + p.N + n);
        STORE(C, p.c_off + c, h * gelu(g));
      } else {
        STORE(C, p.c_off + c, epilogue(Cs[at + col], m, n, c));
      }
    }
    barrier();  // Cs is read before another pass's sums land
  }
}
