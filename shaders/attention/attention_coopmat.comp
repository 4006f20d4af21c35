#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_cooperative_matrix : require
#extension GL_KHR_memory_scope_semantics : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
// Flash attention on matrix units (VK_KHR_cooperative_matrix): attention.comp's
// operands, push constants and chain of dispatches over key ranges (the running
// state [batch, Nq, heads, D + 2]: unnormalised output, max, sum), with both
// products on matrix units. A workgroup takes BQ queries of one head of one sample
// and walks the keys BK at a time:
//   S = Q K^T (fp16 operands, fp32 sums) -> shared memory;
//   the online softmax over S's rows in fp32: new max, the rescale of what came
//   before, P = exp(S - max) in fp16, and the running sum;
//   O = O * rescale + P V, with O in shared memory (fp32).
// D is padded with zeros to DP, a multiple of the fragments; keys past the range
// and queries past Nq are masked, so every edge is exact. The fragments of each
// product go to the subgroups in turn, each computed whole by one, so the result
// does not depend on the driver's subgroup size.
#include "common.glsl"
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const uint MM = 16;  // the matrix units' shape (kernel_matrix_shape)
layout(constant_id = 2) const uint MN = 16;
layout(constant_id = 3) const uint MK = 16;
layout(constant_id = 4) const uint BQ = 16;  // queries a workgroup (a multiple of MM)
layout(constant_id = 5) const uint BK = 16;  // keys a step (a multiple of MN and MK)
layout(constant_id = 6) const uint DP = 64;  // D padded (a multiple of MK and MN)
layout(constant_id = 7) const int D = 64;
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

const uint PAD = 8;  // halves: rows of 16-byte multiples
const uint QS = DP + PAD, KS = DP + PAD, VS = DP + PAD, PS = BK + PAD;
shared float16_t Qs[BQ * QS];  // [query][d]
shared float16_t Ks[BK * KS];  // [key][d]: B of Q K^T, read column-major
shared float16_t Vs[BK * VS];  // [key][d]
shared float16_t Ps[BQ * PS];  // [query][key]
// S [BQ][BK] and then P V [BQ][DP] of the same step, in turn
shared float Work[BQ * (BK > DP ? BK : DP)];
shared float Os[BQ * DP];
shared float row_max[BQ], row_sum[BQ], rescale[BQ];

void main() {
  const uint lid = gl_LocalInvocationIndex, wg = gl_WorkGroupSize.x;
  const int q0 = int(gl_WorkGroupID.x * BQ), h = int(gl_WorkGroupID.y), b = int(gl_WorkGroupID.z);
  const int qbase = p.q_off + b * p.q_sb + h * D;
  const int kbase = p.k_off + b * p.k_sb + h * D, vbase = p.v_off + b * p.v_sb + h * D;

  for (uint e = lid; e < BQ * DP; e += wg) {
    const uint r = e / DP, c = e % DP;
    const int i = q0 + int(r);
    Qs[r * QS + c] = float16_t(i < p.Nq && c < D ? LOAD(Q, qbase + i * p.q_sn + int(c)) : 0.0);
    float o = 0.0;
    if (p.first == 0 && i < p.Nq && c < D) o = LOAD(S, p.s_off + ((b * p.Nq + i) * p.H + h) * (D + 2) + int(c));
    Os[e] = o;
  }
  for (uint r = lid; r < BQ; r += wg) {
    const int i = q0 + int(r);
    const int row = ((b * p.Nq + min(i, p.Nq - 1)) * p.H + h) * (D + 2);
    row_max[r] = p.first == 0 ? LOAD(S, p.s_off + row + D) : -3.402823466e38;
    row_sum[r] = p.first == 0 ? LOAD(S, p.s_off + row + D + 1) : 0.0;
  }

  for (int j0 = p.k_begin; j0 < p.k_end; j0 += int(BK)) {
    barrier();  // the previous step is done with Ks, Vs and Work
    for (uint e = lid; e < BK * DP; e += wg) {
      const uint r = e / DP, c = e % DP;
      const int j = j0 + int(r);
      const bool inside = j < p.k_end && c < D;
      Ks[r * KS + c] = float16_t(inside ? LOAD(K, kbase + j * p.k_sn + int(c)) : 0.0);
      Vs[r * VS + c] = float16_t(inside ? LOAD(V, vbase + j * p.v_sn + int(c)) : 0.0);
    }
    barrier();
    // S = Q K^T, a fragment a subgroup at a time
    for (uint f = gl_SubgroupID; f < (BQ / MM) * (BK / MN); f += gl_NumSubgroups) {
      const uint fi = f / (BK / MN), fj = f % (BK / MN);
      coopmat<float, gl_ScopeSubgroup, MM, MN, gl_MatrixUseAccumulator> acc =
          coopmat<float, gl_ScopeSubgroup, MM, MN, gl_MatrixUseAccumulator>(0.0);
      for (uint k = 0; k < DP; k += MK) {
        coopmat<float16_t, gl_ScopeSubgroup, MM, MK, gl_MatrixUseA> a;
        coopmat<float16_t, gl_ScopeSubgroup, MK, MN, gl_MatrixUseB> bk;
        coopMatLoad(a, Qs, fi * MM * QS + k, QS, gl_CooperativeMatrixLayoutRowMajor);
        coopMatLoad(bk, Ks, fj * MN * KS + k, KS, gl_CooperativeMatrixLayoutColumnMajor);
        acc = coopMatMulAdd(a, bk, acc);
      }
      coopMatStore(acc, Work, fi * MM * BK + fj * MN, BK, gl_CooperativeMatrixLayoutRowMajor);
    }
    barrier();
    // the online softmax, a row an invocation
    const int keys = min(int(BK), p.k_end - j0);
    for (uint r = lid; r < BQ; r += wg) {
      float m = row_max[r];
      for (int j = 0; j < keys; ++j) m = max(m, Work[r * BK + j] * p.scale);
      const float c = exp(row_max[r] - m);
      float sum = 0.0;
      for (uint j = 0; j < BK; ++j) {
        const float w = int(j) < keys ? exp(Work[r * BK + j] * p.scale - m) : 0.0;
        sum += w;
        Ps[r * PS + j] = float16_t(w);
      }
      row_sum[r] = row_sum[r] * c + sum;
      row_max[r] = m;
      rescale[r] = c;
    }
    barrier();
    // P V into Work
    for (uint f = gl_SubgroupID; f < (BQ / MM) * (DP / MN); f += gl_NumSubgroups) {
      const uint fi = f / (DP / MN), fj = f % (DP / MN);
      coopmat<float, gl_ScopeSubgroup, MM, MN, gl_MatrixUseAccumulator> acc =
          coopmat<float, gl_ScopeSubgroup, MM, MN, gl_MatrixUseAccumulator>(0.0);
      for (uint k = 0; k < BK; k += MK) {
        coopmat<float16_t, gl_ScopeSubgroup, MM, MK, gl_MatrixUseA> a;
        coopmat<float16_t, gl_ScopeSubgroup, MK, MN, gl_MatrixUseB> bv;
        coopMatLoad(a, Ps, fi * MM * PS + k, PS, gl_CooperativeMatrixLayoutRowMajor);
        coopMatLoad(bv, Vs, k * VS + fj * MN, VS, gl_CooperativeMatrixLayoutRowMajor);
        acc = coopMatMulAdd(a, bv, acc);
      }
      coopMatStore(acc, Work, fi * MM * DP + fj * MN, DP, gl_CooperativeMatrixLayoutRowMajor);
    }
    barrier();
    for (uint e = lid; e < BQ * DP; e += wg) Os[e] = Os[e] * rescale[e / DP] + Work[e];
  }
  barrier();

  for (uint e = lid; e < BQ * DP; e += wg) {
    const uint r = e / DP, c = e % DP;
    const int i = q0 + int(r);
    if (i >= p.Nq || c >= D) continue;
    if (p.last == 1) {
      STORE(O, p.o_off + b * p.o_sb + i * p.o_sn + h * D + int(c), Os[e] / row_sum[r]);
    } else {
      const int row = ((b * p.Nq + i) * p.H + h) * (D + 2);
      STORE(O, p.o_off + row + int(c), Os[e]);
      if (c == 0) {
        STORE(O, p.o_off + row + D, row_max[r]);
        STORE(O, p.o_off + row + D + 1, row_sum[r]);
      }
    }
  }
}
