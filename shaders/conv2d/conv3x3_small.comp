#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// Kernels conv3x3_small (fp32 weights as vec4 texels) and conv3x3_small_h8 (H8 1: fp16
// weights packed 8 halves to an RGBA32UI texel): a 3x3 convolution, stride 1
// (padding 1) or 2 (padding 1, or the VAE's 0 top/left and 1 bottom/right), for
// images too small to give the 8 lanes of a lavapipe SIMD vector 8
// pixel tiles that share the weights (conv3x3_vec4.comp). Here the lanes share the
// pixels instead: all invocations of a workgroup compute the same tile, TR whole rows
// of the WO-wide image, each for its own 8 output channels. The tile's input rows are
// then the same fetch in every lane (about one load), and a lane's only per-lane
// fetches are its weights: per input channel 9 of them (fp16: one texel a tap, fp32:
// two) feed 9 * TR * WO * 2 vec4 FMAs. A step fetches CB channels' rows and weights,
// then takes one output pixel at a time, its 8 sums in registers over the step's
// taps: lavapipe keeps the TR * WO * 8 sums of a lane on the stack, and updating
// every sum once a tap stored each again after every multiply-add (1.4-3x slower,
// most on Mesa 25). Each sum still runs over the channels, then the taps, in order.
// The weights come blocked as
// [Cp / BW, Ci * 9, BW] (conv2d.cpp: Cp is Co rounded up to eights, the extra channels
// zero and never stored). The output rows are whole vec4 texels.
#include "common.glsl"
#ifndef H8
#define H8 0
#endif
// The bias and the residual are push constants (p.bias_on, p.residual_on), not
// specialization constants: each constant value would be a pipeline of its own, and
// lavapipe compiles this unrolled body for every one at its first dispatch (seconds
// each). Where one is off, its binding holds some other tensor of the same format and
// the (uniform) branch below skips it. So is the weights' block width (p.bw: 8 or 16
// output channels, by how Co pads), which only sets where a lane's weights start.
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int WO = 4;   // the output's width: 4, 8 or 12
layout(constant_id = 2) const int TR = 4;   // output rows per tile; Ho % TR == 0
layout(constant_id = 3) const int S = 1;    // stride, both axes: 1 or 2
layout(constant_id = 4) const int PAD = 1;  // top and left padding: 1, or 0 (S = 2)
layout(constant_id = 5) const int CB = 1;   // input channels a step: Ci % CB == 0
layout(constant_id = 6) const int R4 = 1;   // 1: R bound as vec4 texels (r_off a multiple of 4)
layout(constant_id = 7) const int ROW_LOOP = 0;  // 1: the output rows in a loop (common.glsl)
INPUT(0, X4);
#if H8
layout(set = 0, binding = 1) uniform utextureBuffer W4;
#define WPT 8  // weights per texel
#else
INPUT(1, W4);
#define WPT 4
#endif
INPUT(2, BIASV);
INPUT(3, R);
OUTPUT4(4, Y);  // y_off, y_sb in elements, multiples of 4
layout(push_constant) uniform P {
  int Ci, H, Co, Cp;  // H: the input's
  int x_off4, x_sb4, w_off4, w_blk4;  // in texels; w_blk4: one block of the weights
  int bias_off, r_off, y_off, y_sb;
  float div;
  int bias_on, residual_on;  // 1: add the bias / the residual
  int bw;  // output channels per block of the weights: 8 or 16
} p;

// The epilogue, one output row at a time: sums holds acc, and store_row reads it with
// a constant row where the rows are unrolled (the copy then costs nothing) and a
// varying one in the row loop that ROW_LOOP picks (common.glsl, ROW_STEP), so acc
// itself is only ever indexed by constants. bias8: the lane's 8 biases.
vec4 sums[TR][WO][2];
float bias8[8];

void store_row(int r, int co0, int oy0, int b) {
  const int npix = p.H / S * WO;
  [[unroll]] for (int c = 0; c < 8; ++c) {
    const int co = co0 + c;
    if (co >= p.Co) break;  // the padding channels
    [[unroll]] for (int q = 0; q < WO / 4; ++q) {
      const int o = b * p.y_sb + co * npix + (oy0 + r) * WO + 4 * q;
      vec4 v = vec4(sums[r][4 * q][c >> 2][c & 3], sums[r][4 * q + 1][c >> 2][c & 3], sums[r][4 * q + 2][c >> 2][c & 3],
                    sums[r][4 * q + 3][c >> 2][c & 3]) + bias8[c];
      // (lavapipe runs this under a mask even where no lane takes it: one fetch, not four)
      if (p.residual_on == 1 && R4 == 1) v += texelFetch(R, (p.r_off + o) >> 2);
      if (p.residual_on == 1 && R4 == 0)
        v += vec4(LOAD(R, p.r_off + o), LOAD(R, p.r_off + o + 1), LOAD(R, p.r_off + o + 2), LOAD(R, p.r_off + o + 3));
      STORE4(Y, (p.y_off + o) >> 2, v / p.div);
    }
  }
}

void main() {
  const int co0 = int(gl_WorkGroupID.x * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * 8;
  const int oy0 = int(gl_WorkGroupID.y) * TR, b = int(gl_WorkGroupID.z);
  if (co0 >= p.Cp) return;
  const int row4 = S * WO / 4, plane4 = p.H * row4;  // the input is S * WO wide

  vec4 acc[TR][WO][2];
  [[unroll]] for (int r = 0; r < TR; ++r)
    [[unroll]] for (int j = 0; j < WO; ++j) acc[r][j][0] = acc[r][j][1] = vec4(0.0);

  int xbase = p.x_off4 + b * p.x_sb4;
  int wi = p.w_off4 + co0 / p.bw * p.w_blk4 + co0 % p.bw / WPT;  // the lane's first tap, in texels
  const int tap_step = p.bw / WPT;  // texels from one tap's weights to the next
  for (int ci = 0; ci < p.Ci; ci += CB, xbase += CB * plane4) {
    // seg[c][r][PAD + x]: channel ci + c, input row S * oy0 + r - PAD, column x; the
    // columns past the input are the padding
    float seg[CB][S * (TR - 1) + 3][S * WO + 2];
    [[unroll]] for (int c = 0; c < CB; ++c)
      [[unroll]] for (int r = 0; r < S * (TR - 1) + 3; ++r) {
        const int iy = S * oy0 + r - PAD;
        const bool ok = iy >= 0 && iy < p.H;
        const int t = xbase + c * plane4 + (ok ? iy : 0) * row4;
        seg[c][r][0] = seg[c][r][S * WO] = seg[c][r][S * WO + 1] = 0.0;  // the input row's data overwrites its own
        [[unroll]] for (int q = 0; q < row4; ++q) {
          const vec4 v = ok ? texelFetch(X4, t + q) : vec4(0.0);
          seg[c][r][PAD + 4 * q] = v.x, seg[c][r][PAD + 4 * q + 1] = v.y, seg[c][r][PAD + 4 * q + 2] = v.z,
                            seg[c][r][PAD + 4 * q + 3] = v.w;
        }
      }
    vec4 w[CB][9][2];
    [[unroll]] for (int c = 0; c < CB; ++c)
      [[unroll]] for (int tap = 0; tap < 9; ++tap, wi += tap_step) {
#if H8
        const uvec4 h = texelFetch(W4, wi);
        w[c][tap][0] = vec4(unpackHalf2x16(h.x), unpackHalf2x16(h.y));
        w[c][tap][1] = vec4(unpackHalf2x16(h.z), unpackHalf2x16(h.w));
#else
        w[c][tap][0] = texelFetch(W4, wi), w[c][tap][1] = texelFetch(W4, wi + 1);
#endif
      }
    // each output pixel's 8 sums in registers over the CB channels' taps
    [[unroll]] for (int r = 0; r < TR; ++r)
      [[unroll]] for (int j = 0; j < WO; ++j) {
        vec4 a0 = acc[r][j][0], a1 = acc[r][j][1];
        [[unroll]] for (int c = 0; c < CB; ++c)
          [[unroll]] for (int tap = 0; tap < 9; ++tap) {
            const float xv = seg[c][S * r + tap / 3][S * j + tap % 3];
            a0 = fma(vec4(xv), w[c][tap][0], a0);
            a1 = fma(vec4(xv), w[c][tap][1], a1);
          }
        acc[r][j][0] = a0, acc[r][j][1] = a1;
      }
  }

  [[unroll]] for (int r = 0; r < TR; ++r)
    [[unroll]] for (int j = 0; j < WO; ++j) sums[r][j][0] = acc[r][j][0], sums[r][j][1] = acc[r][j][1];
  [[unroll]] for (int c = 0; c < 8; ++c) bias8[c] = p.bias_on == 1 ? LOAD(BIASV, p.bias_off + min(co0 + c, p.Co - 1)) : 0.0;
  EACH_ROW(r, TR, store_row(r, co0, oy0, b));
}
