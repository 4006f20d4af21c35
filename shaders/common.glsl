// Shared by every kernel: the binding convention (inputs are uniform texel
// buffers, the output a storage texel buffer whose format the build picks,
// OUT_FORMAT = r32f or r16f, or an fp32 storage buffer) and small index helpers.
// Arithmetic is fp32.

// Inputs are declared as textureBuffer (an image with no sampler, fetched with
// texelFetch through GL_EXT_samplerless_texture_functions), not samplerBuffer:
// a sampled image of Dim Buffer is invalid in SPIR-V 1.6 and newer drivers warn
// about it (Mesa 25 lavapipe, through the validation callback).
#extension GL_EXT_samplerless_texture_functions : require
#define INPUT(b, name) layout(set = 0, binding = b) uniform textureBuffer name
// OUTPUT4: an output written 4 elements per store (Dispatcher::window_vec4); texel
// i holds elements 4i..4i+3. STORAGE_OUT = 1 (the "f32s" and "f16s" variants): the
// output is a storage buffer, which lavapipe writes several times faster than a
// texel buffer (fp16 ones need storageBuffer16BitAccess).
#if STORAGE_OUT && OUT_HALF
#extension GL_EXT_shader_16bit_storage : require
#define OUTPUT(b, name) layout(std430, set = 0, binding = b) writeonly restrict buffer name##_block { float16_t name[]; }
#define OUTPUT4(b, name) layout(std430, set = 0, binding = b) writeonly restrict buffer name##_block { f16vec4 name[]; }
#elif STORAGE_OUT
#define OUTPUT(b, name) layout(std430, set = 0, binding = b) writeonly restrict buffer name##_block { float name[]; }
#define OUTPUT4(b, name) layout(std430, set = 0, binding = b) writeonly restrict buffer name##_block { vec4 name[]; }
#else
#define OUTPUT(b, name) layout(set = 0, binding = b, OUT_FORMAT) uniform writeonly imageBuffer name
#define OUTPUT4(b, name) layout(set = 0, binding = b, OUT4_FORMAT) uniform writeonly imageBuffer name
#endif

#define LOAD(buf, i) texelFetch(buf, int(i)).x
// fp16 outputs: a value past fp16's range becomes NaN, not the largest half (some
// drivers, lavapipe among them, saturate on conversion), so an overflow reaches
// the stage's output where the pipeline sees it and redoes the stage in fp32.
#if OUT_HALF
float fp16_checked(float v) { return abs(v) <= 65504.0 ? v : uintBitsToFloat(0x7fc00000u); }
vec4 fp16_checked(vec4 v) { return vec4(fp16_checked(v.x), fp16_checked(v.y), fp16_checked(v.z), fp16_checked(v.w)); }
#endif
#if OUT_HALF && STORAGE_OUT
#define STORE(buf, i, v) buf[int(i)] = float16_t(fp16_checked(v))
#define STORE4(buf, i, v) buf[int(i)] = f16vec4(fp16_checked(vec4(v)))
#elif OUT_HALF
#define STORE(buf, i, v) imageStore(buf, int(i), vec4(fp16_checked(v)))
#define STORE4(buf, i, v) imageStore(buf, int(i), fp16_checked(vec4(v)))
#elif STORAGE_OUT
#define STORE(buf, i, v) buf[int(i)] = (v)
#define STORE4(buf, i, v) buf[int(i)] = (v)
#else
#define STORE(buf, i, v) imageStore(buf, int(i), vec4(v))
#define STORE4(buf, i, v) imageStore(buf, int(i), (v))
#endif

// ROW_LOOP, a specialization constant of the register-blocked kernels (conv3x3_small,
// conv3x3_vec4, gemm_vec4, attention_rows): 0 writes the output rows of an
// invocation's block unrolled, 1 in a real loop over them, from a copy of the
// accumulators indexed by the loop's row (the accumulators themselves only ever by
// constants). Lavapipe compiles every unrolled store into a per-lane loop of its own:
// from Mesa 25 on that made most of a kernel's compile time, while Mesa 22.3 compiled
// and ran the varying index slower (vk::Context::row_loops picks; docs/lavapipe-kernels.md). EACH_ROW(r, n, STMT) runs STMT for r = 0 ..
// n - 1 the way ROW_LOOP says.
#define EACH_ROW(r, n, STMT)                                     \
  if (ROW_LOOP == 1) {                                           \
    [[dont_unroll]] for (int r = 0; r < (n); ++r) { STMT; }      \
  } else {                                                       \
    [[unroll]] for (int r = 0; r < (n); ++r) { STMT; }           \
  }

// 1-D kernels use workgroups of WG1 invocations and loop over their items with a
// grid stride, so a capped number of workgroups covers any size. Indices are built
// from gl_WorkGroupID and gl_LocalInvocationID: lavapipe evaluates
// gl_GlobalInvocationID about 100x slower (measured on unary.comp).
#define WG1 64
#define GRID_LOOP(i, n) \
  for (uint i = gl_WorkGroupID.x * WG1 + gl_LocalInvocationID.x; i < (n); i += gl_NumWorkGroups.x * WG1)

// The row and column of item i of a grid-stride loop over rows of d items, kept by
// addition as i steps: lavapipe's x86 targets have no SIMD integer division, so a /
// and % per item cost more than most kernels' arithmetic (the *_vec4.comp kernels).
struct RowCursor {
  uint row, col, d, step_rows, step_cols;
};
RowCursor row_cursor(uint i, uint stride, uint d) { return RowCursor(i / d, i % d, d, stride / d, stride % d); }
void advance(inout RowCursor c) {
  c.row += c.step_rows, c.col += c.step_cols;
  if (c.col >= c.d) c.col -= c.d, ++c.row;
}
// A grid-stride loop over n items of rows d long, with `rc` the item's RowCursor.
#define GRID_LOOP_ROWS(i, rc, n, d)                                                         \
  const uint i##_stride = gl_NumWorkGroups.x * WG1;                                         \
  uint i = gl_WorkGroupID.x * WG1 + gl_LocalInvocationID.x;                                 \
  for (RowCursor rc = row_cursor(i, i##_stride, (d)); i < (n); i += i##_stride, advance(rc))

float silu(float x) { return x / (1.0 + exp(-x)); }

// erf from the Chebyshev fit of erfc in Numerical Recipes (fractional error of
// erfc below 1.2e-7), so GELU stays within about 1e-7 of torch's exact erf GELU.
float erf_approx(float x) {
  float z = abs(x);
  float t = 1.0 / (1.0 + 0.5 * z);
  float poly = -z * z - 1.26551223 +
      t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (-0.18628806 + t * (0.27886807 +
      t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
  float erfc_z = t * exp(poly);
  return x >= 0.0 ? 1.0 - erfc_z : erfc_z - 1.0;
}

// GELU as torch.nn.functional.gelu(approximate="none").
float gelu(float x) { return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752)); }
vec4 gelu4(vec4 x) { return vec4(gelu(x.x), gelu(x.y), gelu(x.z), gelu(x.w)); }
