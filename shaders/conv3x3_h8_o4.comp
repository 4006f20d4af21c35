#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// conv3x3_vec4_o4 with fp16 weights packed 8 halves to a texel (see conv3x3_vec4.glsl)
#define VEC4_OUT 1
#define H8 1
#include "conv3x3_vec4.glsl"
