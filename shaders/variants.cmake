# Kernels built from one source with other defines, beside the kernel each source
# gives under its own name with its defaults (every shaders/<op>/*.comp is one).
#   diffcalib_shader_variant(NAME SOURCE DEFINE=VALUE...)
# VEC4_OUT 1: the output written as vec4 texels (Dispatcher::window_vec4).
# H8 1: fp16 operands read packed, 8 halves to an RGBA32UI texel (Dispatcher::window_packed8).
diffcalib_shader_variant(gemm_vec4_o4      gemm/gemm_vec4.comp          VEC4_OUT=1)
diffcalib_shader_variant(gemm_h8           gemm/gemm_vec4.comp          H8=1)
diffcalib_shader_variant(gemm_h8_o4        gemm/gemm_vec4.comp          VEC4_OUT=1 H8=1)
diffcalib_shader_variant(conv3x3_vec4_o4   conv2d/conv3x3_vec4.comp     VEC4_OUT=1)
diffcalib_shader_variant(conv3x3_h8        conv2d/conv3x3_vec4.comp     H8=1)
diffcalib_shader_variant(conv3x3_h8_o4     conv2d/conv3x3_vec4.comp     VEC4_OUT=1 H8=1)
diffcalib_shader_variant(conv3x3_small_h8  conv2d/conv3x3_small.comp    H8=1)
diffcalib_shader_variant(attention_rows_h8 attention/attention_rows.comp H8=1)
# Cooperative-matrix kernels (*_coopmat.comp) need a glslang that knows
# GL_KHR_cooperative_matrix; cmake/shaders.cmake builds them only with one.
diffcalib_shader_variant(conv_coopmat      gemm/gemm_coopmat.comp       CONV=1)
