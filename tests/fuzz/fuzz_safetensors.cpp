#include "engine/error.h"
#include "engine/io/tensor_file.h"
#include "tests/fuzz/fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    auto f = diffcalib::io::open_safetensors(diffcalib::fuzz::input_file(data, size, ".safetensors"));
    for (const auto& [key, t] : f->tensors()) (void)f->load(key);
  } catch (const diffcalib::Error&) {
  }
  return 0;
}
