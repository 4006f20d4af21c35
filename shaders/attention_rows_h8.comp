#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// attention_rows.glsl with fp16 k and v read packed, 8 halves a texel
#define H8 1
#include "attention_rows.glsl"
