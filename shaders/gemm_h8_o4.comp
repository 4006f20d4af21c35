#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// gemm_h8 with C written 4 elements per store (Dispatcher::window_vec4 of C)
#define VEC4_OUT 1
#define H8 1
#include "gemm_vec4.glsl"
