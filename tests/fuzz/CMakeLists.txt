# libFuzzer targets (clang only): cmake -DDIFFCALIB_FUZZ=ON with CXX=clang++; run scripts/fuzz.
foreach(target safetensors torch npy config image)
  add_executable(fuzz_${target} fuzz_${target}.cpp)
  target_link_libraries(fuzz_${target} PRIVATE diffcalib_engine)
  target_compile_options(fuzz_${target} PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_${target} PRIVATE -fsanitize=fuzzer)
endforeach()
