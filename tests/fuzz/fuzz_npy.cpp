#include "engine/error.h"
#include "engine/io/npy.h"
#include "tests/fuzz/fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    (void)diffcalib::io::read_npy(diffcalib::fuzz::input_file(data, size, ".npy"));
  } catch (const diffcalib::Error&) {
  }
  return 0;
}
