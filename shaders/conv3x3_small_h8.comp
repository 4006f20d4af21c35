#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// 3x3 convolution of small images, lanes on output channels, fp16 weights packed 8 halves to a texel (see conv3x3_small.glsl)
#define H8 1
#include "conv3x3_small.glsl"
