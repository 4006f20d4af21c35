#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// attention_rows.glsl with k and v read as vec4 texels
#include "attention_rows.glsl"
