#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
#define VEC4_OUT 0
#include "gemm_vec4.glsl"
