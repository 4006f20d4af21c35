// DDIM against diffusers' DDIMScheduler, and the whole DiffCalib loop against the
// reference steps run with diffusers components (tools/golden/make_golden.py).
#include <gtest/gtest.h>

#include <unistd.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>

#include "engine/diffusion/ddim.h"
#include "engine/diffusion/framing.h"
#include "engine/diffusion/memory_plan.h"
#include "engine/util/random.h"
#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/io/config.h"
#include "engine/io/image.h"
#include "engine/io/tensor_file.h"
#include "engine/io/npy.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;

namespace {
const std::string kGolden = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/golden/";
HostTensor golden(const std::string& name) { return io::read_npy(kGolden + name + ".npy"); }

diffusion::DdimScheduler sd21_scheduler() {
  return diffusion::DdimScheduler::from_config(io::Config::load(kGolden + "scheduler/scheduler_config.json"));
}

HostTensor pipeline_image() {
  io::LoadedImage img = io::load_image(kGolden + "pipeline_image.ppm", 100000000);
  for (float& v : img.rgb.data) v = v * 2.0f - 1.0f;  // x/255*2-1
  return img.rgb;
}

class PipelineTest : public VulkanTest {};
}  // namespace

TEST(Ddim, TimestepsAndAlphasMatchDiffusers) {
  auto s = sd21_scheduler();
  nlohmann::json ref = io::read_json(kGolden + "ddim.json");
  EXPECT_EQ(s.timesteps(10), ref["timesteps"].get<std::vector<int>>());
  auto alphas = ref["alphas_cumprod"].get<std::vector<double>>();
  ASSERT_EQ(alphas.size(), 1000u);
  for (int t = 0; t < 1000; ++t) EXPECT_EQ(s.alpha_cumprod(t), static_cast<float>(alphas[t])) << "t=" << t;
  EXPECT_EQ(s.final_alpha_cumprod(), static_cast<float>(ref["final_alpha_cumprod"].get<double>()));
}

TEST(Ddim, StepMatchesDiffusersBitForBit) {
  auto s = sd21_scheduler();
  HostTensor x = golden("ddim_x"), v = golden("ddim_v");
  for (int t : {901, 1}) {
    std::vector<float> got = x.data;
    s.step(v.data, t, 10, got);
    HostTensor want = golden("ddim_x_prev_" + std::to_string(t));
    expect_close(HostTensor(x.shape, got), want, 0, 1e-7, "ddim step t=" + std::to_string(t));
  }
}

TEST(Ddim, SpacingsAsDiffusers) {
  nlohmann::json j = io::read_json(kGolden + "scheduler/scheduler_config.json");
  j["timestep_spacing"] = "trailing";
  EXPECT_EQ(diffusion::DdimScheduler::from_config(io::Config(j, "t")).timesteps(10),
            (std::vector<int>{999, 899, 799, 699, 599, 499, 399, 299, 199, 99}));
  j["timestep_spacing"] = "linspace";
  EXPECT_EQ(diffusion::DdimScheduler::from_config(io::Config(j, "l")).timesteps(10),
            (std::vector<int>{999, 888, 777, 666, 555, 444, 333, 222, 111, 0}));
  EXPECT_THROW(sd21_scheduler().timesteps(0), Error);
}

TEST(Noise, SeededGeneratorIsStandardNormalAndReproducible) {
  util::NormalGenerator a(42), b(42), c(43);
  std::vector<float> x = a.take(200000), y = b.take(200000), z = c.take(10);
  EXPECT_EQ(x, y);
  EXPECT_NE(std::vector<float>(x.begin(), x.begin() + 10), z);
  double m = 0, v = 0;
  for (float f : x) m += f;
  m /= x.size();
  for (float f : x) v += (f - m) * (f - m);
  v /= x.size();
  EXPECT_NEAR(m, 0.0, 0.01);
  EXPECT_NEAR(v, 1.0, 0.01);
}

TEST_F(PipelineTest, BothManifestVariantsMatchTheReferenceAtANonSquareSize) {
  HostTensor image = pipeline_image();
  ASSERT_EQ(image.shape, (Shape{3, 48, 64}));
  for (const char* variant : {"best", "pcd"}) {
    const std::string manifest = std::string(variant) == "best" ? "" : kGolden + "diffcalib_pcd.json";
    diffusion::Pipeline p(runtime(), kGolden, DType::f32, manifest);
    diffusion::RunOptions o;
    o.ensemble = 3;
    o.steps = 4;
    o.noise = golden(std::string("pipeline_") + variant + "_noise");
    diffusion::RunResult r = p.run(image, o);
    expect_close(r.incident, golden(std::string("pipeline_") + variant + "_incident"), 0, 1e-4,
                 std::string(variant) + " incident");
    expect_close(r.depth, golden(std::string("pipeline_") + variant + "_depth"), 0, 1e-4, std::string(variant) + " depth");
    EXPECT_EQ(r.member_incident.size(), 3u);

    // members in chunks of 2 give the same bits as one batch of 3
    o.max_batch = 2;
    diffusion::RunResult chunked = p.run(image, o);
    EXPECT_EQ(chunked.incident.data, r.incident.data) << variant;
    EXPECT_EQ(chunked.depth.data, r.depth.data) << variant;
  }
}

// The whole pipeline on matrix units (the cooperative-matrix family, fp16) against
// diffusers' goldens: within 2e-2 of each map's range, the models' fp16 rule, and
// about as close as fp16 storage on the device's own kernels comes (printed beside).
class PipelineOnMatrixUnits : public VulkanTest {
 protected:
  void SetUp() override { SKIP_WITHOUT_COOPMAT(); }
};

TEST_F(PipelineOnMatrixUnits, MatchesTheReference) {
  HostTensor image = pipeline_image();
  for (const char* variant : {"best", "pcd"}) {
    const std::string manifest = std::string(variant) == "best" ? "" : kGolden + "diffcalib_pcd.json";
    diffusion::RunOptions o;
    o.ensemble = 3;
    o.steps = 4;
    o.noise = golden(std::string("pipeline_") + variant + "_noise");
    diffusion::Pipeline units(*coopmat_runtime(), kGolden, DType::f16, manifest);
    diffusion::Pipeline own(runtime(), kGolden, DType::f16, manifest);
    const diffusion::RunResult r = units.run(image, o), base = own.run(image, o);
    for (const auto& [got, own_got, map] : {std::tuple{&r.incident, &base.incident, "incident"},
                                            std::tuple{&r.depth, &base.depth, "depth"}}) {
      const HostTensor want = golden(std::string("pipeline_") + variant + "_" + map);
      const Diff d = compare(*got, want), d_own = compare(*own_got, want);
      EXPECT_LE(d.max_abs, 2e-2 * d.max_ref) << variant << " " << map << " on matrix units";
      std::printf("pipeline %s %-8s fp16: max abs error %.3g on matrix units, %.3g on the device's kernels (max |ref| %.3g)\n",
                  variant, map, d.max_abs, d_own.max_abs, d.max_ref);
    }
  }
}

TEST(DepthEnsemble, AffineCopiesAlignToOneMapAndOutliersLoseTheMedian) {
  const int64_t H = 4, W = 5;
  std::vector<float> base(H * W);
  for (size_t i = 0; i < base.size(); ++i) base[i] = 0.1f + 0.04f * static_cast<float>(i);
  std::vector<std::vector<float>> members;
  for (auto [s, t] : std::vector<std::pair<float, float>>{{1, 0}, {0.5f, 0.2f}, {2, -0.1f}}) {
    std::vector<float> m(base.size());
    for (size_t i = 0; i < m.size(); ++i) m[i] = s * base[i] + t;
    members.push_back(m);
  }
  HostTensor d = diffusion::ensemble_depth(members, H, W);
  for (size_t i = 0; i < base.size(); ++i) EXPECT_NEAR(d.data[i], static_cast<float>(i) / (base.size() - 1), 1e-5);
  members.push_back(std::vector<float>(base.size(), 0.5f));  // a flat outlier
  members.push_back(members[0]);
  d = diffusion::ensemble_depth(members, H, W);
  EXPECT_NEAR(d.data.front(), 0.0, 1e-6);
  EXPECT_NEAR(d.data.back(), 1.0, 1e-6);
  EXPECT_LT(d.data[3], d.data[4]);  // order survives
}

TEST_F(PipelineTest, BadNoiseAndSizesAreClearErrors) {
  diffusion::Pipeline p(runtime(), kGolden, DType::f32);
  diffusion::RunOptions o;
  o.ensemble = 3;
  o.steps = 2;
  o.noise = HostTensor({3, 8, 6, 8});  // the "best" manifest takes 4 channels
  try {
    p.run(pipeline_image(), o);
    FAIL();
  } catch (const ParameterError& e) {  // named as the options spell it, not as a flag
    EXPECT_EQ(e.parameter(), "noise");
    EXPECT_EQ(std::string(e.what()).find("noise must be float32 [3, 4, 6, 8]"), 0u) << e.what();
  }
  o.noise.reset();
  EXPECT_THROW(p.run(HostTensor({3, 50, 64}), o), Error);  // not a multiple of 8
  EXPECT_THROW(diffusion::Pipeline(runtime(), kGolden + "no-such-folder", DType::f32), Error);
}

namespace {

HostTensor random_latent(int64_t c, int64_t h, int64_t w, uint32_t seed) {
  std::mt19937 rng(seed);
  return random_tensor({c, h, w}, rng, -2.0f, 2.0f);
}

}  // namespace

// The same inputs and seed on one device: bit-identical outputs, twice over.
TEST_F(PipelineTest, SameSeedGivesBitIdenticalRuns) {
  diffusion::Pipeline p(runtime(), kGolden, DType::f32);
  diffusion::RunOptions o;
  o.ensemble = 2;
  o.steps = 2;
  o.seed = 7;
  const diffusion::RunResult a = p.run(pipeline_image(), o), b = p.run(pipeline_image(), o);
  EXPECT_EQ(a.incident.data, b.incident.data);
  EXPECT_EQ(a.depth.data, b.depth.data);
  o.seed = 8;
  EXPECT_NE(p.run(pipeline_image(), o).incident.data, a.incident.data);
}

// Once a stage's executor has uploaded its weights, nothing of the checkpoint stays
// on the host: no parameter values, and no map of the file (the lazy parameters'
// sources, which hold it, are dropped). /proc/self/maps lists the process's maps.
TEST_F(PipelineTest, WeightsAreNotKeptOnTheHostAfterUpload) {
  auto mapped = [](const std::string& part) {
    std::ifstream maps("/proc/self/maps");
    const std::string file = std::filesystem::canonical(kGolden + part + "/diffusion_pytorch_model.safetensors");
    for (std::string line; std::getline(maps, line);)
      if (line.find(file) != std::string::npos) return true;
    return false;
  };
  diffusion::Pipeline p(runtime(), kGolden, DType::f32);
  diffusion::RunOptions o;
  o.ensemble = 2;
  o.steps = 2;
  const diffusion::RunResult r = p.run(pipeline_image(), o);
  EXPECT_FALSE(r.incident.data.empty());
  EXPECT_FALSE(mapped("unet")) << "the U-Net's checkpoint is still mapped after its upload";
  EXPECT_FALSE(mapped("vae")) << "the VAE's checkpoint is still mapped after its upload";
  // and the check can see a map: a file the process holds open is listed
  io::MappedFile held(kGolden + "unet/diffusion_pytorch_model.safetensors");
  EXPECT_TRUE(mapped("unet"));
}

// Benchmarks without a checkpoint: a folder of configs only runs with random
// weights (deterministic per tensor name) and an all-zero 2-token embedding; the
// same folder without random weights is a clear error.
TEST_F(PipelineTest, ConfigsOnlyFolderRunsWithRandomWeights) {
  namespace fs = std::filesystem;
  const fs::path dir = fs::temp_directory_path() / ("diffcalib-configs-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  for (const char* part : {"unet", "vae", "scheduler"}) fs::create_directories(dir / part);
  fs::copy_file(kGolden + "unet/config.json", dir / "unet" / "config.json");
  fs::copy_file(kGolden + "vae/config.json", dir / "vae" / "config.json");
  fs::copy_file(kGolden + "scheduler/scheduler_config.json", dir / "scheduler" / "scheduler_config.json");
  EXPECT_THROW(diffusion::Pipeline(runtime(), dir.string(), DType::f32), Error);
  diffusion::RunOptions o;
  o.ensemble = 2;
  o.steps = 2;
  diffusion::RunResult a, b;
  {
    diffusion::Pipeline p(runtime(), dir.string(), DType::f32, "", true);
    a = p.run(pipeline_image(), o);
  }
  {
    diffusion::Pipeline p(runtime(), dir.string(), DType::f32, "", true);
    b = p.run(pipeline_image(), o);
  }
  fs::remove_all(dir);
  ASSERT_EQ(a.incident.shape, (Shape{pipeline_image().shape[1], pipeline_image().shape[2], 3}));
  for (float v : a.incident.data) ASSERT_TRUE(std::isfinite(v));
  EXPECT_EQ(a.incident.data, b.incident.data);
  // random weights are not the checkpoint's: the golden model gives another map
  diffusion::Pipeline real(runtime(), kGolden, DType::f32);
  EXPECT_NE(real.run(pipeline_image(), o).incident.data, a.incident.data);
}

// Under a budget too small for the whole decode, the plan tiles it; the blended
// tiles stay close to the untiled decode. Tolerance: the decoder's group norms and
// mid-block attention see one tile's statistics, so this is not bit-equal (the
// random golden VAE is a harsh case; trained VAEs are smoother).
TEST_F(PipelineTest, SmallMemoryBudgetTilesTheDecodeCloseToTheWhole) {
  const int64_t h = 12, w = 16;
  diffusion::Pipeline whole(runtime(), kGolden, DType::f32);
  const diffusion::RunPlan unlimited = whole.plan(h * 8, w * 8, 4);
  ASSERT_FALSE(unlimited.decode_tiled(h, w));
  // a budget between one tile's needs and the whole decoder's
  const uint64_t budget = diffusion::with_headroom(unlimited.decoder.total()) - 1;
  auto small = budget_runtime(budget);
  diffusion::Pipeline tiled(*small, kGolden, DType::f32);
  const diffusion::RunPlan plan = tiled.plan(h * 8, w * 8, 4);
  ASSERT_TRUE(plan.decode_tiled(h, w)) << plan.describe(4, h, w);
  EXPECT_GT(plan.overlap, 0);
  EXPECT_LT(plan.unet_batch, 5);

  const HostTensor z = random_latent(4, h, w, 5);
  const std::vector<float> a = whole.decode(z.data, h, w, unlimited), b = tiled.decode(z.data, h, w, plan);
  ASSERT_EQ(a.size(), b.size());
  double max_abs = 0, sum_abs = 0, range = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    max_abs = std::max(max_abs, static_cast<double>(std::abs(a[i] - b[i])));
    sum_abs += std::abs(a[i] - b[i]);
    range = std::max(range, static_cast<double>(std::abs(a[i])));
  }
  const double mean_abs = sum_abs / static_cast<double>(a.size());
  EXPECT_LT(mean_abs, 0.10 * range) << "mean |tiled - whole| " << mean_abs << ", max " << max_abs << ", range " << range;
  // and a whole run under that budget works end to end (the U-Net chunked too)
  diffusion::RunOptions o;
  o.ensemble = 3;
  o.steps = 2;
  const diffusion::RunResult r = tiled.run(HostTensor({3, h * 8, w * 8}, 0.1f), o);
  EXPECT_TRUE(r.plan.decode_tiled(h, w));
  for (float v : r.incident.data) ASSERT_TRUE(std::isfinite(v));
  // the smallest plan that still does not fit is an honest error
  auto tiny = budget_runtime(64 << 10);
  diffusion::Pipeline none(*tiny, kGolden, DType::f32);
  EXPECT_THROW(none.plan(h * 8, w * 8, 4), Error);
}

// CPU devices' graphs take Winograd convolutions, whose weights are larger. Under
// a budget they do not fit and the direct convolutions do, the plan turns them off
// for every stage instead of failing: SD-2.1 at 256x256 (shape-only graphs), where
// they add 332 MiB to the U-Net's weights.
TEST(MemoryPlan, WinogradYieldsToABudgetOnlyItsWeightsExceed) {
  const std::string dir = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/data/sd21-config/";
  const auto unet = models::UNetConfig::parse(io::Config::load(dir + "unet/config.json"));
  const auto vae = models::VaeConfig::parse(io::Config::load(dir + "vae/config.json"));
  auto one_call = [&](bool winograd, DType dt = DType::f32) {
    return diffusion::with_headroom(diffusion::unet_memory(unet, dt, 1, 32, 32, 2, KernelOptions{.cpu = true, .winograd = winograd}).memory.total());
  };
  ASSERT_GT(one_call(true), one_call(false));
  diffusion::PlanRequest r;
  r.height = r.width = 256, r.ensemble = 2, r.kernels.cpu = true;
  r.budget = one_call(false);  // the direct U-Net, one member a call
  diffusion::RunPlan p = diffusion::plan_run(unet, vae, DType::f32, r);
  EXPECT_FALSE(p.winograd);
  EXPECT_EQ(p.unet_batch, 1);
  EXPECT_NE(p.describe(2, 32, 32).find("direct convolutions"), std::string::npos) << p.describe(2, 32, 32);
  r.budget = one_call(true);
  EXPECT_TRUE(diffusion::plan_run(unet, vae, DType::f32, r).winograd);
  // fp16 graphs the same (their Winograd weights are fp32: 8x the fp16 ones)
  ASSERT_GT(one_call(true, DType::f16), one_call(false, DType::f16));
  r.budget = one_call(false, DType::f16);
  EXPECT_FALSE(diffusion::plan_run(unet, vae, DType::f16, r).winograd);
  r.budget = one_call(true, DType::f16);
  EXPECT_TRUE(diffusion::plan_run(unet, vae, DType::f16, r).winograd);
  // a budget neither fits is the direct plan's error, with its smaller need
  r.budget = one_call(false) - (1 << 20);
  try {
    diffusion::plan_run(unet, vae, DType::f32, r);
    ADD_FAILURE() << "a budget below the direct U-Net's need was accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("one U-Net call"), std::string::npos) << e.what();
  }
  // GPU kernels have no Winograd to drop
  r.kernels.cpu = false;
  r.budget = diffusion::with_headroom(diffusion::unet_memory(unet, DType::f32, 1, 32, 32, 2, KernelOptions{}).memory.total());
  EXPECT_TRUE(diffusion::plan_run(unet, vae, DType::f32, r).winograd);
}

// The decode takes the fewest tiles that fit, then the least decoding: a tile's group
// norms and attention see only the tile, so many thin strips stray further from the
// whole decode than a few wide ones. The shipped model at 4096x4096 under lavapipe's
// 2^27 elements a binding (its decoder holds 32 x 4096 x 8t for strips of t latent
// rows): by least work alone 86 strips of 7, now 6 of 107.
TEST(MemoryPlan, DecodeTakesTheFewestTilesThatFit) {
  const std::string dir = std::string(DIFFCALIB_SOURCE_DIR) + "/models/diffcalib-default/";
  const auto unet = models::UNetConfig::parse(io::Config::load(dir + "unet/config.json"));
  const auto vae = models::VaeConfig::parse(io::Config::load(dir + "vae/config.json"));
  diffusion::PlanRequest r;
  r.height = r.width = 4096, r.ensemble = 1, r.kernels.cpu = true;
  r.max_activation_elements = diffusion::activation_limit(uint64_t{1} << 27, 16);
  const diffusion::RunPlan p = diffusion::plan_run(unet, vae, DType::f32, r);
  ASSERT_TRUE(p.decode_tiled(512, 512)) << p.describe(1, 512, 512);
  EXPECT_LE(p.decoder.largest_activation, r.max_activation_elements);
  const size_t tiles = diffusion::tile_starts(512, p.tile_h, p.overlap).size() *
                       diffusion::tile_starts(512, p.tile_w, p.overlap).size();
  EXPECT_EQ(tiles, 6u) << p.describe(1, 512, 512);
  EXPECT_EQ(std::min(p.tile_h, p.tile_w), 107) << p.describe(1, 512, 512);
}

// The pipeline builds its graphs as its plan says: with CPU kernels (on any device) the
// shipped model's U-Net has one Winograd convolution (its 16x16 upsampler, 128
// channels); under a budget for the direct U-Net alone a whole run works, within 1e-3
// of the Winograd run and not equal to it (a pipeline that built Winograd graphs
// anyway would give the same bits).
TEST_F(PipelineTest, RunsWithoutWinogradWhereItsWeightsDoNotFit) {
  const std::string model = std::string(DIFFCALIB_SOURCE_DIR) + "/models/diffcalib-default";
  auto cpu = budget_runtime(0, "cpu");
  diffusion::Pipeline whole(*cpu, model, DType::f32);
  auto one_call = [&](bool winograd) {
    return diffusion::with_headroom(
        diffusion::unet_memory(whole.unet_config(), DType::f32, 1, 16, 16, 2, KernelOptions{.cpu = true, .winograd = winograd}).memory.total());
  };
  ASSERT_GT(one_call(true), one_call(false));
  auto small = budget_runtime(one_call(false), "cpu");
  diffusion::Pipeline direct(*small, model, DType::f32);
  diffusion::RunOptions o;
  o.ensemble = 1;
  o.steps = 2;
  HostTensor image({3, 128, 128});  // the model's size: the upsampler's 16x16 output has 64 tiles of 2x2
  for (size_t i = 0; i < image.data.size(); ++i) image.data[i] = std::sin(0.05f * static_cast<float>(i % 997));
  const diffusion::RunResult a = whole.run(image, o), b = direct.run(image, o);
  EXPECT_TRUE(a.plan.winograd);
  EXPECT_FALSE(b.plan.winograd) << b.plan.describe(1, 16, 16);
  ASSERT_EQ(a.incident.data.size(), b.incident.data.size());
  double max_abs = 0;
  for (size_t i = 0; i < a.incident.data.size(); ++i)
    max_abs = std::max(max_abs, static_cast<double>(std::abs(a.incident.data[i] - b.incident.data[i])));
  EXPECT_LT(max_abs, 1e-3);
  EXPECT_NE(a.incident.data, b.incident.data);  // the other convolutions ran
}

// The decoder is tiled where one of its activations would exceed the device's
// per-binding limit, budget or not: SD's VAE at 768x768 holds 256 x 768 x 768
// elements, past lavapipe's 2^27, and its convolutions need a whole sample in one
// binding. The shipped model's decoder holds 32 x 128 x 128 (524,288) at its top, its
// encoder at most 16 x 128 x 128, so a limit of 400,000 elements tiles only the decode.
TEST_F(PipelineTest, DecodeIsTiledWhereAnActivationWouldExceedABinding) {
  const std::string model = std::string(DIFFCALIB_SOURCE_DIR) + "/models/diffcalib-default";
  const uint64_t limit = 400000;
  diffusion::Pipeline whole(runtime(), model, DType::f32);
  diffusion::Pipeline small(small_binding_runtime(limit), model, DType::f32);
  const diffusion::RunPlan unlimited = whole.plan(128, 128, 2), plan = small.plan(128, 128, 2);
  ASSERT_FALSE(unlimited.decode_tiled(16, 16));
  ASSERT_GT(unlimited.decoder.largest_activation, limit);
  ASSERT_TRUE(plan.decode_tiled(16, 16)) << plan.describe(2, 16, 16);
  EXPECT_LE(plan.decoder.largest_activation, limit);
  // strips, the cheapest tiling: 2 of 16 x 9 latent pixels, either way round (1.125x
  // the whole decode; squares would take 4 of 9 x 9, 1.27x)
  const int64_t across = plan.tile_w == 16 ? plan.tile_h : plan.tile_w;
  EXPECT_EQ(std::max(plan.tile_h, plan.tile_w), 16) << plan.describe(2, 16, 16);
  EXPECT_EQ(across, 9) << plan.describe(2, 16, 16);
  EXPECT_EQ(diffusion::tile_starts(16, across, plan.overlap).size(), 2u) << plan.describe(2, 16, 16);

  diffusion::RunOptions o;
  o.ensemble = 2;
  o.steps = 2;
  const HostTensor image = pipeline_image();
  const diffusion::RunResult a = whole.run(image, o), b = small.run(image, o);
  EXPECT_TRUE(b.plan.decode_tiled(16, 16));
  ASSERT_EQ(a.incident.data.size(), b.incident.data.size());
  double sum = 0;
  for (size_t i = 0; i < a.incident.data.size(); ++i) {
    ASSERT_TRUE(std::isfinite(b.incident.data[i]));
    sum += std::abs(a.incident.data[i] - b.incident.data[i]);
  }
  // a trained VAE's incident map tiles smoothly (unit vectors: |components| <= 1)
  EXPECT_LT(sum / static_cast<double>(a.incident.data.size()), 0.02);
}

// A latent far outside fp16's range overflows the fp16 decoder; the pipeline
// redoes it in fp32 (once noted on stderr) and gives the fp32 decoder's bits.
TEST_F(PipelineTest, Fp16VaeOverflowFallsBackToFp32) {
  const int64_t h = 4, w = 6;
  HostTensor z = random_latent(4, h, w, 9);
  for (float& v : z.data) v *= 1e20f;  // far past 65504: fp16 activations overflow, fp32 ones do not
  diffusion::Pipeline fp32(runtime(), kGolden, DType::f32), fp16(runtime(), kGolden, DType::f16);
  const diffusion::RunPlan plan32 = fp32.plan(h * 8, w * 8, 1), plan16 = fp16.plan(h * 8, w * 8, 1);
  const std::vector<float> want = fp32.decode(z.data, h, w, plan32);
  bool fell_back = false;
  const std::vector<float> got = fp16.decode(z.data, h, w, plan16, &fell_back);
  EXPECT_TRUE(fell_back);
  EXPECT_EQ(got, want);
  for (float v : got) ASSERT_TRUE(std::isfinite(v));
  // an ordinary latent after that: still fp32 (the fallback is sticky), still finite
  fell_back = false;
  const HostTensor normal = random_latent(4, h, w, 10);
  EXPECT_EQ(fp16.decode(normal.data, h, w, plan16, &fell_back), fp32.decode(normal.data, h, w, plan32));
}

// Letterbox framing (diffcalib.json "resize"): the region an image lands in, the
// canvas the network sees, and the crops back. The numbers are the training
// recipe's (tools/train/train.py fit_region) for the same sizes.
TEST(Framing, RegionsAgreeWithTheTrainingRecipe) {
  using diffusion::fit_region;
  auto same = [](const diffusion::Region& r, std::array<int64_t, 4> want) {
    return r.x == want[0] && r.y == want[1] && r.width == want[2] && r.height == want[3];
  };
  EXPECT_TRUE(same(fit_region(1920, 1080, 128, 128, false), {0, 0, 128, 128}));  // squash fills the canvas
  EXPECT_TRUE(same(fit_region(1920, 1080, 128, 128, true), {0, 28, 128, 72}));
  EXPECT_TRUE(same(fit_region(128, 85, 128, 128, true), {0, 21, 128, 85}));
  EXPECT_TRUE(same(fit_region(96, 128, 128, 128, true), {16, 0, 96, 128}));
  EXPECT_TRUE(same(fit_region(300, 300, 128, 128, true), {0, 0, 128, 128}));
  EXPECT_TRUE(same(fit_region(1000, 3, 128, 128, true), {0, 63, 128, 1}));  // a side never rounds to 0
  EXPECT_TRUE(same(fit_region(400, 100, 64, 48, true), {0, 16, 64, 16}));    // a non-square canvas: the tighter side
  EXPECT_TRUE(same(fit_region(100, 400, 64, 48, true), {26, 0, 12, 48}));
  EXPECT_THROW(fit_region(0, 10, 64, 64, true), Error);
}

TEST(Framing, CanvasHoldsTheImageInItsRegionAndGreyAround) {
  std::mt19937 rng(5);
  const HostTensor rgb = random_tensor({3, 6, 10}, rng, 0.0f, 1.0f);
  const diffusion::Region g = diffusion::fit_region(10, 6, 10, 10, true);
  ASSERT_EQ(g.y, 2);
  const HostTensor canvas = diffusion::frame_image(rgb, 10, 10, g);
  ASSERT_EQ(canvas.shape, (Shape{3, 10, 10}));
  for (int64_t c = 0; c < 3; ++c)
    for (int64_t y = 0; y < 10; ++y)
      for (int64_t x = 0; x < 10; ++x) {
        const float v = canvas.data[static_cast<size_t>((c * 10 + y) * 10 + x)];
        if (y < 2 || y >= 8) EXPECT_EQ(v, 0.0f) << y;
        else EXPECT_EQ(v, rgb.data[static_cast<size_t>((c * 6 + y - 2) * 10 + x)] * 2.0f - 1.0f);  // same size: not resampled
      }
  // the crops take the region back out, in either layout
  EXPECT_EQ(diffusion::crop_chw(canvas, g).shape, (Shape{3, 6, 10}));
  HostTensor hwc({10, 10, 2});
  for (size_t i = 0; i < hwc.data.size(); ++i) hwc.data[i] = static_cast<float>(i);
  const HostTensor cut = diffusion::crop_hwc(hwc, {3, 2, 4, 5});
  ASSERT_EQ(cut.shape, (Shape{5, 4, 2}));
  EXPECT_EQ(cut.data.front(), static_cast<float>((2 * 10 + 3) * 2));
  EXPECT_EQ(cut.data.back(), static_cast<float>(((2 + 4) * 10 + 3 + 3) * 2 + 1));
  EXPECT_THROW(diffusion::crop_hwc(hwc, {8, 0, 4, 4}), Error);
}

// A letterboxed run is the canvas run with its maps cropped to the region, and
// the aligned depth is computed inside the region only.
TEST_F(PipelineTest, LetterboxRegionCropsEveryMap) {
  diffusion::Pipeline p(runtime(), kGolden, DType::f32, kGolden + "diffcalib_pcd.json");
  HostTensor image = pipeline_image();  // 64 x 48
  for (float& v : image.data) v = (v + 1.0f) / 2.0f;
  const diffusion::Region g = diffusion::fit_region(64, 48, 64, 64, true);
  const HostTensor canvas = diffusion::frame_image(image, 64, 64, g);
  diffusion::RunOptions o;
  o.ensemble = 2;
  o.steps = 2;
  const diffusion::RunResult whole = p.run(canvas, o);
  o.region = g;
  const diffusion::RunResult cut = p.run(canvas, o);
  EXPECT_EQ(cut.incident.shape, (Shape{48, 64, 3}));
  EXPECT_EQ(cut.incident.data, diffusion::crop_hwc(whole.incident, g).data);
  EXPECT_EQ(cut.depth.data, diffusion::crop_hwc(whole.depth, g).data);
  ASSERT_EQ(cut.member_incident.size(), 2u);
  EXPECT_EQ(cut.member_incident[1].data, diffusion::crop_hwc(whole.member_incident[1], g).data);
  ASSERT_EQ(cut.depth_aligned.shape, (Shape{48, 64}));
  auto [lo, hi] = std::minmax_element(cut.depth_aligned.data.begin(), cut.depth_aligned.data.end());
  EXPECT_EQ(*lo, 0.0f);  // min-max normalised over the region itself
  EXPECT_EQ(*hi, 1.0f);
}
