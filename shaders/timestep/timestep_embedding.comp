#version 450
#extension GL_GOOGLE_include_directive : require
// Sinusoidal timestep embedding as diffusers' get_timestep_embedding: the
// frequencies come precomputed (fp32, as torch computes them); arg = t * freq in
// fp32, then sin/cos with a three-part Cody-Waite reduction and Cephes polynomials,
// so large arguments (t near 1000) stay accurate on every device.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, T);
INPUT(1, FREQ);
OUTPUT(2, Y);
layout(push_constant) uniform P { uint batch, half_dim, dim, flip; } p;

// x = k * pi/2 + r, |r| <= pi/4; returns (sin x, cos x)
vec2 sincos_reduced(float x) {
  precise float k = floor(x * 0.636619772367581343 + 0.5);
  precise float r = x - k * 1.5703125;
  r = r - k * 4.837512969970703125e-4;
  r = r - k * 7.54978995489188216e-8;
  float z = r * r;
  float s = r + r * z * (-1.6666654611e-1 + z * (8.3321608736e-3 + z * -1.9515295891e-4));
  float c = 1.0 - 0.5 * z + z * z * (4.166664568298827e-2 + z * (-1.388731625493765e-3 + z * 2.443315711809948e-5));
  int q = int(k) & 3;
  if (q == 0) return vec2(s, c);
  if (q == 1) return vec2(c, -s);
  if (q == 2) return vec2(-s, -c);
  return vec2(-c, s);
}

void main() {
  GRID_LOOP(i, p.batch * p.dim) {
    uint b = i / p.dim, j = i % p.dim;
    float y = 0.0;
    if (j < 2u * p.half_dim) {
      uint f = j % p.half_dim;
      bool first = j < p.half_dim;
      precise float arg = LOAD(T, b) * LOAD(FREQ, f);
      vec2 sc = sincos_reduced(arg);
      // diffusers: cat(sin, cos), or cat(cos, sin) with flip_sin_to_cos
      bool want_sin = (p.flip == 0u) == first;
      y = want_sin ? sc.x : sc.y;
    }
    STORE(Y, i, y);
  }
}
