#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// gemm_vec4 over fp16 A and B packed 8 halves to a texel (see gemm_vec4.glsl)
#define VEC4_OUT 0
#define H8 1
#include "gemm_vec4.glsl"
