// The smallest program that embeds diffcalib (docs/embedding.md): calibrates the
// images it is given with one Calibrator and prints their intrinsics.
//   calibrate-images [--model DIR] IMAGE...
#include <cstdio>
#include <string>
#include <vector>

#include "calib/calibrator.h"

int main(int argc, char** argv) {
  using namespace diffcalib;
  calib::CalibratorOptions options;  // the shipped model, fp32, the best Vulkan device
  std::vector<std::string> images;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--model" && i + 1 < argc) options.model = argv[++i];
    else images.push_back(a);
  }
  if (images.empty()) {
    std::fprintf(stderr, "usage: %s [--model DIR] IMAGE...\n", argv[0]);
    return 2;
  }
  try {
    calib::Calibrator cal(options);
    calib::CalibrateOptions o;
    o.ensemble = 2;
    o.steps = 4;
    for (const std::string& path : images) {
      int64_t calls = 0;
      const calib::Calibration c = cal.calibrate_file(path, o, [&](const diffusion::Progress& p) {
        calls += p.stage == diffusion::Progress::Stage::denoise;
        return true;  // false would stop the run (Cancelled)
      });
      std::printf("%s: fx %.2f fy %.2f cx %.2f cy %.2f (%lldx%lld), %lld U-Net calls\n", path.c_str(), c.k.fx, c.k.fy,
                  c.k.cx, c.k.cy, static_cast<long long>(c.k.width), static_cast<long long>(c.k.height),
                  static_cast<long long>(calls));
    }
  } catch (const Error& e) {
    std::fprintf(stderr, "%s: error: %s\n", argv[0], e.what());
    return 1;
  }
  return 0;
}
