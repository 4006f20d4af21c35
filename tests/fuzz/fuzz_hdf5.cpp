// The MonoCalib / WildCamera HDF5 reader (eval/hdf5.h) on arbitrary files: listing
// the samples and reading each must end in an Error, never a crash or a leak.
#include "engine/error.h"
#include "eval/hdf5.h"
#include "tests/fuzz/fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string path = diffcalib::fuzz::input_file(data, size, ".h5");
  try {
    for (const std::string& group : diffcalib::eval::list_monocalib_samples(path)) {
      try {
        (void)diffcalib::eval::read_monocalib_sample(path, group);
      } catch (const diffcalib::Error&) {
      }
    }
  } catch (const diffcalib::Error&) {
  }
  return 0;
}
