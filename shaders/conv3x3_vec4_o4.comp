#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// 3x3 convolution over vec4 texel rows, Y written 4 elements per store (Dispatcher::window_vec4 of Y): see conv3x3_vec4.glsl
#define VEC4_OUT 1
#include "conv3x3_vec4.glsl"
