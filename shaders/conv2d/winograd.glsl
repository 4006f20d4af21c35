// Shared by the Winograd transforms, F(4x4, 3x3) (winograd_in.comp, winograd_out.comp)
// and F(2x2, 3x3) (winograd2_in.comp, winograd2_out.comp): their push constants, as
// conv2d_winograd.cpp fills them, and the output transforms' epilogue. Include after
// the bindings (the output transforms': M4, BIASV, R4, Y and the HAS_BIAS, RESIDUAL
// constants). F(2x2) dispatches whole pairs of tiles: t0 and nt are even.
#ifdef WINOGRAD_OUTPUT
layout(push_constant) uniform P {
  int Co, H, Wd;           // the output's channels and size
  int tiles_x, tiles, t0, nt;  // this dispatch's tiles: t0 .. t0 + nt - 1 of the window's samples
  int m_off4, y_off4, y_sb4, r_off4;  // in texels
  int bias_off;
  float div;
} p;

// Output row `y` of channel `co` of sample `b`, texel tx4 along W: (v + bias +
// residual) / div, as the direct kernel does. Rows past the image (a last tile row
// that H does not fill) are not written.
void store_output_row(int b, int co, int y, int tx4, vec4 v) {
  if (y >= p.H) return;
  const int row4 = p.Wd >> 2;
  const int i = b * p.y_sb4 + (co * p.H + y) * row4 + tx4;
  if (HAS_BIAS == 1) v += LOAD(BIASV, p.bias_off + co);
  if (RESIDUAL == 1) v = texelFetch(R4, p.r_off4 + i) + v;
  STORE4(Y, p.y_off4 + i, v / p.div);
}
#else
layout(push_constant) uniform P {
  int Ci, H, Wd;           // the input's channels and size
  int tiles_x, tiles;      // tiles across, tiles of one sample
  int t0, nt;              // this dispatch's tiles: t0 .. t0 + nt - 1 of the window's samples
  int x_off4, x_sb4, v_off4;  // in texels
} p;
#endif
