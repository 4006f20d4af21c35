// Every JSON file of a model folder: U-Net and VAE configs, the scheduler config
// and the diffcalib.json manifest, parsed from the same input.
#include "engine/diffusion/ddim.h"
#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/models/unet.h"
#include "engine/models/vae.h"
#include "tests/fuzz/fuzz_common.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace diffcalib;
  const std::string path = fuzz::input_file(data, size, ".json");
  auto attempt = [&](auto&& f) {
    try {
      f();
    } catch (const Error&) {
    }
  };
  attempt([&] { (void)models::UNetConfig::parse(io::Config::load(path)); });
  attempt([&] { (void)models::VaeConfig::parse(io::Config::load(path)); });
  attempt([&] {
    auto s = diffusion::DdimScheduler::from_config(io::Config::load(path));
    (void)s.timesteps(10);
  });
  attempt([&] { (void)diffusion::Manifest::load(path); });
  return 0;
}
