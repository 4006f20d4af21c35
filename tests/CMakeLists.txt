find_package(GTest REQUIRED)
include(GoogleTest)

add_library(diffcalib_testing STATIC testing.cpp)
target_link_libraries(diffcalib_testing PUBLIC diffcalib_engine GTest::gtest)

function(diffcalib_test name)
  add_executable(${name} ${name}.cpp)
  target_link_libraries(${name} PRIVATE diffcalib_testing GTest::gtest_main)
  target_compile_definitions(${name} PRIVATE DIFFCALIB_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES ENVIRONMENT "DIFFCALIB_CACHE_DIR=${CMAKE_BINARY_DIR}/pipeline-cache")
endfunction()

diffcalib_test(test_half)
diffcalib_test(test_vk)
diffcalib_test(test_ops)
diffcalib_test(test_graph)

add_test(NAME cli_errors COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_errors.sh $<TARGET_FILE:diffcalib>)
set_tests_properties(cli_errors PROPERTIES ENVIRONMENT "DIFFCALIB_CACHE_DIR=${CMAKE_BINARY_DIR}/pipeline-cache")
diffcalib_test(test_models)
diffcalib_test(test_io)
add_test(NAME cli_info COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_info.sh $<TARGET_FILE:diffcalib> ${CMAKE_SOURCE_DIR})
diffcalib_test(test_pipeline)
