#version 450
#extension GL_GOOGLE_include_directive : require
// Nearest-neighbour resize of NCHW planes as torch.nn.functional.interpolate
// (mode="nearest"): src = min(floor(dst * scale), in - 1), scale = in / out in fp32.
#include "common.glsl"
layout(local_size_x = WG1) in;
INPUT(0, X);
OUTPUT(1, Y);
layout(push_constant) uniform P { uint n, H, W, OH, OW, x_off, y_off; float scale_h, scale_w; } p;

void main() {
  GRID_LOOP(i, p.n) {
    uint ox = i % p.OW, r = i / p.OW;
    uint oy = r % p.OH, plane = r / p.OH;
    uint sy = min(uint(floor(float(oy) * p.scale_h)), p.H - 1);
    uint sx = min(uint(floor(float(ox) * p.scale_w)), p.W - 1);
    STORE(Y, p.y_off + i, LOAD(X, p.x_off + (plane * p.H + sy) * p.W + sx));
  }
}
