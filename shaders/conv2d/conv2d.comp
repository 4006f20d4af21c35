#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// 2-D convolution (NCHW, OIHW weights) as an implicit GEMM: M = output channels,
// N = output pixels, K = Ci*KH*KW gathered on the fly (no im2col buffer). Each
// invocation computes TM channels x TN pixels in registers. KH, KW are
// specialization constants, so 3x3 and 1x1 loops unroll.
#include "common.glsl"
layout(local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const int TM = 4;
layout(constant_id = 3) const int TN = 4;
layout(constant_id = 4) const int KH = 3;
layout(constant_id = 5) const int KW = 3;
layout(constant_id = 6) const int HAS_BIAS = 1;
layout(constant_id = 7) const int RESIDUAL = 0;
INPUT(0, X);
INPUT(1, W);
INPUT(2, BIASV);
INPUT(3, R);
OUTPUT(4, Y);
layout(push_constant) uniform P {
  int Ci, H, Wd, Co, OH, OW;
  int sy, sx, py, px;
  int x_off, x_sb, w_off, bias_off, r_off, y_off, y_sb;
  float div;
} p;

void main() {
  const int n0 = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * TN;   // output pixel
  const int m0 = int(gl_WorkGroupID.y * gl_WorkGroupSize.y + gl_LocalInvocationID.y) * TM;   // output channel
  const int b = int(gl_WorkGroupID.z);
  const int npix = p.OH * p.OW;
  if (n0 >= npix || m0 >= p.Co) return;

  int iy0[TN];
  int ix0[TN];
  [[unroll]] for (int j = 0; j < TN; ++j) {
    int q = min(n0 + j, npix - 1);
    iy0[j] = (q / p.OW) * p.sy - p.py;
    ix0[j] = (q % p.OW) * p.sx - p.px;
  }
  int wrow[TM];
  const int ksize = p.Ci * KH * KW;
  [[unroll]] for (int i = 0; i < TM; ++i) wrow[i] = p.w_off + min(m0 + i, p.Co - 1) * ksize;

  float acc[TM][TN];
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int j = 0; j < TN; ++j) acc[i][j] = 0.0;

  const int plane = p.H * p.Wd;
  int xbase = p.x_off + b * p.x_sb;
  int wk = 0;
  for (int ci = 0; ci < p.Ci; ++ci, xbase += plane) {
    for (int ky = 0; ky < KH; ++ky) {
      for (int kx = 0; kx < KW; ++kx, ++wk) {
        float xv[TN];
        float wv[TM];
        [[unroll]] for (int j = 0; j < TN; ++j) {
          int iy = iy0[j] + ky, ix = ix0[j] + kx;
          bool inside = iy >= 0 && iy < p.H && ix >= 0 && ix < p.Wd;
          float v = LOAD(X, inside ? xbase + iy * p.Wd + ix : xbase);
          xv[j] = inside ? v : 0.0;
        }
        [[unroll]] for (int i = 0; i < TM; ++i) wv[i] = LOAD(W, wrow[i] + wk);
        [[unroll]] for (int i = 0; i < TM; ++i)
          [[unroll]] for (int j = 0; j < TN; ++j) acc[i][j] = fma(wv[i], xv[j], acc[i][j]);
      }
    }
  }

  [[unroll]] for (int i = 0; i < TM; ++i) {
    int co = m0 + i;
    if (co >= p.Co) break;
    float bias = HAS_BIAS == 1 ? LOAD(BIASV, p.bias_off + co) : 0.0;
    [[unroll]] for (int j = 0; j < TN; ++j) {
      int q = n0 + j;
      if (q >= npix) break;
      int o = b * p.y_sb + co * npix + q;
      float v = acc[i][j] + bias;
      if (RESIDUAL == 1) v = LOAD(R, p.r_off + o) + v;
      STORE(Y, p.y_off + o, v / p.div);
    }
  }
}
