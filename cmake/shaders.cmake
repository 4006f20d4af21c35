# Compiles every kernel to SPIR-V with glslangValidator and embeds the words in a
# static library with a name -> code registry (engine/vk/shader_registry.h); no
# shader file is read at run time. A kernel is each shaders/<op>/*.comp under its
# own name, and each variant of shaders/variants.cmake. Every kernel is built four
# times, once per output binding: fp32 or fp16, storage texel buffer or storage
# buffer (f32, f16, f32s, f16s; see shaders/common.glsl).
#
# The cooperative-matrix kernels (*_coopmat.comp, and variants of them) need a
# glslang that knows GL_KHR_cooperative_matrix (glslang 14 and later; Debian 12 has
# 12). DIFFCALIB_COOPMAT_GLSLANG names one, as a command (a list), and defaults to
# the one scripts/setup makes from Debian sid's (build/mesa-sid/bin), else the
# system's. Configure compiles a probe with it; where that fails the family is left
# out, with one line saying so, and every other kernel builds as before.
function(diffcalib_find_coopmat_glslang out)
  set(candidate "${DIFFCALIB_COOPMAT_GLSLANG}")
  if(NOT candidate)
    if(EXISTS ${CMAKE_SOURCE_DIR}/build/mesa-sid/bin/glslangValidator)
      set(candidate ${CMAKE_SOURCE_DIR}/build/mesa-sid/bin/glslangValidator)
    else()
      set(candidate ${GLSLANG_VALIDATOR})
    endif()
  endif()
  set(probe ${CMAKE_CURRENT_BINARY_DIR}/coopmat_probe.comp)
  file(WRITE ${probe} "#version 450
#extension GL_KHR_cooperative_matrix : require
#extension GL_KHR_memory_scope_semantics : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
layout(local_size_x = 32) in;
shared float16_t s[256];
void main() {
  coopmat<float16_t, gl_ScopeSubgroup, 16, 16, gl_MatrixUseA> a;
  coopMatLoad(a, s, 0, 16, gl_CooperativeMatrixLayoutRowMajor);
}
")
  execute_process(COMMAND ${candidate} -V --target-env vulkan1.3 -S comp -o ${probe}.spv ${probe}
                  RESULT_VARIABLE rc OUTPUT_QUIET ERROR_QUIET)
  if(rc EQUAL 0)
    message(STATUS "Cooperative-matrix kernels: built with ${candidate}")
    set(${out} "${candidate}" PARENT_SCOPE)
  else()
    message(STATUS "Cooperative-matrix kernels: left out, ${candidate} cannot compile GL_KHR_cooperative_matrix "
                   "(scripts/setup fetches a glslang that can, or set DIFFCALIB_COOPMAT_GLSLANG)")
    set(${out} "" PARENT_SCOPE)
  endif()
endfunction()

function(diffcalib_embed_shaders target shader_dir)
  diffcalib_find_coopmat_glslang(coopmat_glslang)
  file(GLOB comps CONFIGURE_DEPENDS ${shader_dir}/*/*.comp)
  file(GLOB_RECURSE headers CONFIGURE_DEPENDS ${shader_dir}/*.glsl)
  set(kernels)  # name|source|defines (defines joined by ',')
  foreach(comp ${comps})
    get_filename_component(stem ${comp} NAME_WE)
    list(APPEND kernels "${stem}|${comp}|")
  endforeach()
  macro(diffcalib_shader_variant name source)
    string(JOIN "," defines ${ARGN})
    list(APPEND kernels "${name}|${shader_dir}/${source}|${defines}")
  endmacro()
  include(${shader_dir}/variants.cmake)
  set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS ${shader_dir}/variants.cmake)

  set(out_dir ${CMAKE_CURRENT_BINARY_DIR}/shaders)
  file(MAKE_DIRECTORY ${out_dir})
  set(generated)
  set(entries "")
  set(includes "")
  set(names)
  foreach(kernel ${kernels})
    string(REPLACE "|" ";" parts "${kernel}")
    list(GET parts 0 name)
    list(GET parts 1 comp)
    list(LENGTH parts n)
    set(defines)
    if(n GREATER 2)
      list(GET parts 2 joined)
      if(joined)
        string(REPLACE "," ";" defines "${joined}")
      endif()
    endif()
    set(compiler ${GLSLANG_VALIDATOR})
    set(target_env vulkan1.1)
    if(comp MATCHES "_coopmat\\.comp$")
      if(NOT coopmat_glslang)
        continue()
      endif()
      set(compiler ${coopmat_glslang})
      set(target_env vulkan1.3)  # SPIR-V 1.6, which pipelines with matrix units need
    endif()
    if(name IN_LIST names)
      message(FATAL_ERROR "shader kernel '${name}' is defined twice (${comp})")
    endif()
    list(APPEND names ${name})
    set(define_flags)
    foreach(d ${defines})
      list(APPEND define_flags -D${d})
    endforeach()
    get_filename_component(comp_dir ${comp} DIRECTORY)
    foreach(variant f32 f16 f32s f16s)
      set(storage 0)
      if(variant MATCHES "s$")
        set(storage 1)
      endif()
      if(variant MATCHES "^f16")
        set(fmt r16f)
        set(fmt4 rgba16f)
        set(half 1)
      else()
        set(fmt r32f)
        set(fmt4 rgba32f)
        set(half 0)
      endif()
      set(var "spv_${name}_${variant}")
      set(header ${out_dir}/${name}_${variant}.h)
      add_custom_command(
        OUTPUT ${header}
        COMMAND ${compiler} -V --target-env ${target_env} -S comp -I${shader_dir} -I${comp_dir}
                -DOUT_FORMAT=${fmt} -DOUT4_FORMAT=${fmt4} -DOUT_HALF=${half} -DSTORAGE_OUT=${storage} ${define_flags}
                --vn ${var} -o ${header} ${comp}
        DEPENDS ${comp} ${headers} ${shader_dir}/variants.cmake
        COMMENT "SPIR-V ${name} (${variant})" VERBATIM)
      list(APPEND generated ${header})
      string(APPEND includes "#include \"${name}_${variant}.h\"\n")
      string(APPEND entries "    {\"${name}\", \"${variant}\", ${var}, sizeof(${var}) / sizeof(uint32_t)},\n")
    endforeach()
  endforeach()
  set(registry ${out_dir}/shader_registry.cpp)
  file(WRITE ${registry}.in
"// Generated by cmake/shaders.cmake: the embedded SPIR-V of every shader.
#include <cstdint>
#include \"engine/vk/shader_registry.h\"
${includes}
namespace diffcalib::vk {
static const EmbeddedShader kShaders[] = {
${entries}};
std::span<const EmbeddedShader> embedded_shaders() { return kShaders; }
}  // namespace diffcalib::vk
")
  configure_file(${registry}.in ${registry} COPYONLY)
  add_library(${target} STATIC ${registry} ${generated})
  target_include_directories(${target} PRIVATE ${out_dir} ${CMAKE_SOURCE_DIR})
endfunction()
