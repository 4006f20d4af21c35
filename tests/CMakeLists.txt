find_package(GTest REQUIRED)
include(GoogleTest)

add_library(diffcalib_testing STATIC testing.cpp)
target_link_libraries(diffcalib_testing PUBLIC diffcalib_engine GTest::gtest PRIVATE ZLIB::ZLIB)
add_dependencies(diffcalib_testing diffcalib-prewarm)  # the Prewarmer's compile process

# Labels (docs/testing.md): each test carries its area (ops, models, pipeline, vk,
# io, calib, eval, cli) and, unless it is slow, `quick`: `ctest -L quick` is the
# set to run before every commit. `golden` marks the comparisons with numbers
# diffusers made; scripts/test-newer-mesa runs every ops, models and pipeline test
# again on the newer lavapipe.
set(DIFFCALIB_TEST_ENV "DIFFCALIB_CACHE_DIR=${CMAKE_BINARY_DIR}/pipeline-cache")

# diffcalib_test(NAME LABELS label... [SLOW gtest-pattern] [TIMEOUT s])
# SLOW: the tests (a gtest filter) left out of `quick`.
function(diffcalib_test name)
  cmake_parse_arguments(T "" "SLOW;TIMEOUT" "LABELS" ${ARGN})
  if(NOT T_TIMEOUT)
    set(T_TIMEOUT 600)
  endif()
  add_executable(${name} ${name}.cpp)
  target_link_libraries(${name} PRIVATE diffcalib_testing GTest::gtest_main)
  # started through tests/launch, which another driver's runner may step into
  set_target_properties(${name} PROPERTIES CROSSCOMPILING_EMULATOR ${CMAKE_CURRENT_SOURCE_DIR}/launch)
  target_compile_definitions(${name} PRIVATE DIFFCALIB_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
  set(quick_filter "*")
  set(script "")
  if(T_SLOW)
    set(quick_filter "-${T_SLOW}")
    gtest_discover_tests(${name} TEST_FILTER "${T_SLOW}" TEST_LIST ${name}_slow DISCOVERY_TIMEOUT 60 NO_PRETTY_VALUES
                         PROPERTIES ENVIRONMENT "${DIFFCALIB_TEST_ENV}" TIMEOUT ${T_TIMEOUT})
    string(APPEND script "set_tests_properties(\${${name}_slow} PROPERTIES LABELS \"${T_LABELS}\")\n")
  endif()
  gtest_discover_tests(${name} TEST_FILTER "${quick_filter}" TEST_LIST ${name}_quick DISCOVERY_TIMEOUT 60 NO_PRETTY_VALUES
                       PROPERTIES ENVIRONMENT "${DIFFCALIB_TEST_ENV}" TIMEOUT ${T_TIMEOUT})
  string(APPEND script "set_tests_properties(\${${name}_quick} PROPERTIES LABELS \"${T_LABELS};quick\")\n")
  # labels are lists, which gtest_discover_tests' PROPERTIES cannot carry: they are
  # set on the discovered tests by a script ctest reads after the discovery's
  set(labels_file ${CMAKE_CURRENT_BINARY_DIR}/${name}_labels.cmake)
  file(WRITE ${labels_file} "${script}")
  set_property(DIRECTORY APPEND PROPERTY TEST_INCLUDE_FILES ${labels_file})
endfunction()

# A test that is a command (a script or a program of its own).
function(diffcalib_command_test name)
  cmake_parse_arguments(T "" "TIMEOUT" "LABELS;COMMAND" ${ARGN})
  if(NOT T_TIMEOUT)
    set(T_TIMEOUT 300)
  endif()
  add_test(NAME ${name} COMMAND ${T_COMMAND})
  set_tests_properties(${name} PROPERTIES ENVIRONMENT "${DIFFCALIB_TEST_ENV}" LABELS "${T_LABELS}" TIMEOUT ${T_TIMEOUT})
endfunction()

diffcalib_test(test_half LABELS io)
diffcalib_test(test_vk LABELS vk)
# fp16 runs of every op, and the two convolution sweeps, are the suite's slowest
diffcalib_test(test_ops LABELS ops SLOW "*f16*:*Conv2dAnyKernelStridePadding*:*Conv2dWinograd*:Conv2dFp16.*" TIMEOUT 900)
diffcalib_test(test_graph LABELS vk)
diffcalib_test(test_prewarm LABELS vk)

diffcalib_command_test(cli_errors LABELS cli quick COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_errors.sh $<TARGET_FILE:diffcalib>)
diffcalib_test(test_models LABELS models golden SLOW "*/f16*")
diffcalib_test(test_io LABELS io)
diffcalib_command_test(cli_info LABELS cli quick COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_info.sh $<TARGET_FILE:diffcalib> ${CMAKE_SOURCE_DIR})
diffcalib_command_test(cli_signal LABELS cli quick
                       COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_signal.sh $<TARGET_FILE:diffcalib> ${CMAKE_SOURCE_DIR}/tests/golden)
diffcalib_command_test(cli_collection LABELS cli
                       COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_collection.sh $<TARGET_FILE:diffcalib> $<TARGET_FILE:diffcalib-synth>
                       ${CMAKE_SOURCE_DIR}/models/diffcalib-default)
diffcalib_command_test(install_package LABELS cli COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/install_package.sh ${CMAKE_BINARY_DIR} ${CMAKE_SOURCE_DIR})
add_executable(c_api_smoke c_api_smoke.c)
set_target_properties(c_api_smoke PROPERTIES C_STANDARD 11 C_STANDARD_REQUIRED ON)
target_link_libraries(c_api_smoke PRIVATE diffcalib_c)  # through libdiffcalib.so, as C and FFI users load it
set_target_properties(c_api_smoke PROPERTIES CROSSCOMPILING_EMULATOR ${CMAKE_CURRENT_SOURCE_DIR}/launch)
diffcalib_command_test(c_api_smoke LABELS pipeline quick
                       COMMAND c_api_smoke ${CMAKE_SOURCE_DIR}/tests/golden ${CMAKE_SOURCE_DIR}/tests/golden/pipeline_image.ppm
                       ${PROJECT_VERSION})
diffcalib_test(test_pipeline LABELS pipeline golden)
diffcalib_test(test_solver LABELS calib)
diffcalib_test(test_calibrator LABELS pipeline)
diffcalib_test(test_calibrate LABELS cli pipeline golden)
target_compile_definitions(test_calibrate PRIVATE DIFFCALIB_BINARY="$<TARGET_FILE:diffcalib>")
target_link_libraries(test_calibrate PRIVATE PkgConfig::OIIO)
add_dependencies(test_calibrate diffcalib)
diffcalib_test(test_eval LABELS eval)
diffcalib_test(test_import LABELS pipeline io)
target_compile_definitions(test_eval PRIVATE DIFFCALIB_BINARY="$<TARGET_FILE:diffcalib>")
target_link_libraries(test_eval PRIVATE diffcalib_eval diffcalib_synth PkgConfig::HDF5 Eigen3::Eigen)
add_dependencies(test_eval diffcalib)
diffcalib_command_test(cli_version LABELS cli quick COMMAND diffcalib --version)
set_tests_properties(cli_version PROPERTIES PASS_REGULAR_EXPRESSION "^diffcalib ${PROJECT_VERSION}\n$")
