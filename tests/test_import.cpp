// `diffcalib model import` and `model check` (engine/diffusion/model_import.h) on a
// release-shaped fixture made here: an SD-2.1-shaped base folder (vae/ with a
// pickled .bin, scheduler/, its own 4-channel unet/, text_encoder/) and the
// DiffCalib U-Net (12 channels in, 8 out) as .bin and as .safetensors, each zipped
// as the release is, with the project's tiny test weights.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <filesystem>
#include <fstream>
#include <sstream>

#include "calib/calibrator.h"
#include "engine/diffusion/model_import.h"
#include "engine/error.h"
#include "engine/io/npy.h"
#include "engine/io/tensor_file.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;
namespace fs = std::filesystem;

namespace {

const std::string kGolden = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/golden/";

std::string slurp(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::ostringstream s;
  s << f.rdbuf();
  return s.str();
}

class ImportTest : public TempDirTest {
 protected:
  void SetUp() override {
    TempDirTest::SetUp();
    // the base: the test VAE as a pickle, the scheduler, a 4-channel U-Net config, a text encoder
    base_ = dir_ / "stable-diffusion-2-1";
    fs::create_directories(base_ / "vae");
    fs::copy_file(kGolden + "vae/config.json", base_ / "vae/config.json");
    fs::copy_file(kGolden + "vae/diffusion_pytorch_model.bin", base_ / "vae/diffusion_pytorch_model.bin");
    fs::create_directories(base_ / "scheduler");
    fs::copy_file(kGolden + "scheduler/scheduler_config.json", base_ / "scheduler/scheduler_config.json");
    fs::create_directories(base_ / "unet");
    nlohmann::json sd_unet = io::read_json(kGolden + "unet/config.json");
    sd_unet["in_channels"] = 4, sd_unet["out_channels"] = 4;
    std::ofstream(base_ / "unet/config.json") << sd_unet.dump();
    fs::copy_file(kGolden + "unet/diffusion_pytorch_model.safetensors", base_ / "unet/diffusion_pytorch_model.safetensors");
    fs::create_directories(base_ / "text_encoder");
    std::ofstream(base_ / "text_encoder/config.json") << "{\"architectures\": [\"CLIPTextModel\"]}";
    // the release's U-Net, pickled and as safetensors, each zipped under diffcalib-pcd/unet/
    const auto weights = io::open_tensor_file(kGolden + "unet/diffusion_pytorch_model.safetensors");
    std::map<std::string, HostTensor> tensors;
    for (const auto& [key, t] : weights->tensors()) tensors[key] = HostTensor(t.shape, weights->load(key));
    write_torch_checkpoint((dir_ / "unet.bin").string(), tensors);
    const std::string config = slurp(kGolden + "unet/config.json");
    write_zip((dir_ / "diffcalib-pcd.zip").string(),
              {{"diffcalib-pcd/unet/config.json", config},
               {"diffcalib-pcd/unet/diffusion_pytorch_model.bin", slurp(dir_ / "unet.bin")}});
    write_zip((dir_ / "diffcalib-pcd-safetensors.zip").string(),
              {{"diffcalib-pcd/unet/config.json", config},
               {"diffcalib-pcd/unet/diffusion_pytorch_model.safetensors",
                slurp(kGolden + "unet/diffusion_pytorch_model.safetensors")}});
  }
  diffusion::ImportOptions options(const std::string& unet, const std::string& out) const {
    diffusion::ImportOptions o;
    o.base = base_.string();
    o.unet = unet;
    o.text_embed = kGolden + "empty_text_embed.pt";
    o.variant = "pcd";
    o.out = (dir_ / out).string();
    return o;
  }
  fs::path base_;
};

// The golden pipeline's settings (tools/golden), on the pcd conventions.
calib::CalibrateOptions golden_options() {
  calib::CalibrateOptions o;
  o.processing_width = 64, o.processing_height = 48;
  o.ensemble = 3;
  o.steps = 4;
  o.noise = io::read_npy(kGolden + "pipeline_pcd_noise.npy");
  return o;
}

calib::Calibration calibrate(const std::string& model) {
  calib::CalibratorOptions co;
  co.model = model;
  calib::Calibrator cal(runtime(), co);
  return cal.calibrate_file(kGolden + "pipeline_image.ppm", golden_options());
}

template <typename F>
void expect_refused(F f, const std::string& part) {
  try {
    f();
    ADD_FAILURE() << "not refused (expected '" << part << "')";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
  }
}

}  // namespace

TEST_F(ImportTest, TheReleaseBecomesAFolderThatCalibratesAsTheHandMadeOne) {
  // by hand: the test model with the pcd manifest
  const fs::path hand = dir_ / "by-hand";
  fs::create_directories(hand);
  fs::copy(kGolden + "unet", hand / "unet", fs::copy_options::recursive);
  fs::copy(kGolden + "vae", hand / "vae", fs::copy_options::recursive);
  fs::copy(kGolden + "scheduler", hand / "scheduler", fs::copy_options::recursive);
  fs::copy_file(kGolden + "empty_text_embed.pt", hand / "empty_text_embed.pt");
  fs::copy_file(kGolden + "diffcalib_pcd.json", hand / "diffcalib.json");
  const calib::Calibration want = calibrate(hand.string());

  for (const char* zip : {"diffcalib-pcd.zip", "diffcalib-pcd-safetensors.zip"}) {
    const std::string out = std::string("imported-") + zip;
    const diffusion::ModelIdentity id = diffusion::import_model(options((dir_ / zip).string(), out));
    EXPECT_EQ(id.variant, "pcd");
    EXPECT_EQ(id.precision, "fp32");
    for (const char* file : {"unet/diffusion_pytorch_model.safetensors", "vae/diffusion_pytorch_model.safetensors",
                             "scheduler/scheduler_config.json", "empty_text_embed.safetensors", "diffcalib.json"})
      EXPECT_TRUE(fs::is_regular_file(dir_ / out / file)) << file;
    EXPECT_FALSE(fs::exists(dir_ / out / "text_encoder")) << "only what is used";
    const nlohmann::json manifest = io::read_json((dir_ / out / "diffcalib.json").string());
    EXPECT_EQ(manifest["unet_input_order"], nlohmann::json({"rgb", "incident", "depth"}));
    EXPECT_EQ(manifest["depth_latent_init"], "noise");
    EXPECT_EQ(manifest["sources"]["unet"]["sha256"].get<std::string>().size(), 64u);
    EXPECT_EQ(diffusion::check_model((dir_ / out).string()).files_hashed, 6);  // every file but the manifest

    const calib::Calibration got = calibrate((dir_ / out).string());
    EXPECT_EQ(got.run.incident.data, want.run.incident.data) << zip;
    EXPECT_EQ(got.run.depth.data, want.run.depth.data) << zip;
    EXPECT_EQ(got.k.fx, want.k.fx) << zip;
    EXPECT_EQ(got.intrinsics_json()["model"]["identity"], id.line());
  }
  // fp16 storage: half the U-Net's bytes, and still a working folder
  const diffusion::ModelIdentity half = [&] {
    diffusion::ImportOptions o = options((dir_ / "diffcalib-pcd.zip").string(), "imported-fp16");
    o.precision = DType::f16;
    return diffusion::import_model(o);
  }();
  EXPECT_EQ(half.precision, "fp16");
  EXPECT_LT(static_cast<double>(fs::file_size(dir_ / "imported-fp16/unet/diffusion_pytorch_model.safetensors")),
            0.55 * static_cast<double>(
                       fs::file_size(dir_ / "imported-diffcalib-pcd.zip/unet/diffusion_pytorch_model.safetensors")));
  const calib::Calibration h = calibrate((dir_ / "imported-fp16").string());
  EXPECT_NEAR(h.k.fx, want.k.fx, 1e-2 * want.k.fx);
}

TEST_F(ImportTest, WrongPartsAreRefusedAndLeaveNothing) {
  // the base's own U-Net offered as DiffCalib's
  expect_refused([&] { diffusion::import_model(options((base_ / "unet").string(), "a")); },
                 "this is a Stable Diffusion U-Net, not DiffCalib's");
  // the release's zip cut short
  const std::string zip = slurp(dir_ / "diffcalib-pcd.zip");
  std::ofstream(dir_ / "cut.zip", std::ios::binary) << zip.substr(0, zip.size() / 2);
  expect_refused([&] { diffusion::import_model(options((dir_ / "cut.zip").string(), "b")); }, "not a zip archive");
  // a pickle that would run code
  write_zip((dir_ / "evil.zip").string(), {{"unet/config.json", slurp(kGolden + "unet/config.json")},
                                           {"unet/diffusion_pytorch_model.bin", slurp(kGolden + "refuse/os_system.pt")}});
  expect_refused([&] { diffusion::import_model(options((dir_ / "evil.zip").string(), "c")); },
                 "refusing to load 'posix.system'");
  // a base without scheduler/
  fs::rename(base_ / "scheduler", dir_ / "scheduler-aside");
  expect_refused([&] { diffusion::import_model(options((dir_ / "diffcalib-pcd.zip").string(), "d")); },
                 "no scheduler/scheduler_config.json");
  fs::rename(dir_ / "scheduler-aside", base_ / "scheduler");
  // a damaged entry (its CRC), an unknown variant, an existing output folder
  std::string damaged = zip;
  damaged[damaged.size() / 3] ^= 0x5a;
  std::ofstream(dir_ / "damaged.zip", std::ios::binary) << damaged;
  expect_refused([&] { diffusion::import_model(options((dir_ / "damaged.zip").string(), "e")); }, "fails its CRC-32 check");
  diffusion::ImportOptions v = options((dir_ / "diffcalib-pcd.zip").string(), "f");
  v.variant = "bset";
  expect_refused([&] { diffusion::import_model(v); }, "--variant must be best or pcd");
  fs::create_directories(dir_ / "taken");
  expect_refused([&] { diffusion::import_model(options((dir_ / "diffcalib-pcd.zip").string(), "taken")); },
                 "already exists");
  // nothing half-made: no output folder, no staging folder
  for (const auto& e : fs::directory_iterator(dir_)) {
    const std::string name = e.path().filename().string();
    EXPECT_TRUE(name.find("partial") == std::string::npos && name.size() > 1) << name << " was left behind";
  }
  for (const char* out : {"a", "b", "c", "d", "e", "f"}) EXPECT_FALSE(fs::exists(dir_ / out)) << out;
  // a changed file fails the check
  diffusion::import_model(options((dir_ / "diffcalib-pcd.zip").string(), "good"));
  std::ofstream(dir_ / "good/scheduler/scheduler_config.json", std::ios::app) << " ";
  expect_refused([&] { diffusion::check_model((dir_ / "good").string()); }, "the file changed after the import");
}
