#include "engine/error.h"
#include "engine/io/image.h"
#include "tests/fuzz/fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    // the extension only hints; OpenImageIO sniffs the content
    auto img = diffcalib::io::load_image(diffcalib::fuzz::input_file(data, size, ".img"), 4000000);
    (void)diffcalib::io::resize_image(img.rgb, 16, 16);
  } catch (const diffcalib::Error&) {
  }
  return 0;
}
