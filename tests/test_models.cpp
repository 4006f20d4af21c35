// The U-Net and VAE built from diffusers configs reproduce diffusers' outputs
// (tests/golden, written by tools/golden/make_golden.py with diffusers 0.25 on
// PyTorch 1.13, fp32, fp16 weights). The reference reproduces itself exactly
// between processes, so fp32 must be within 1e-4 max abs.
#include <gtest/gtest.h>

#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "engine/diffusion/ddim.h"
#include "engine/error.h"
#include "engine/io/config.h"
#include "engine/io/npy.h"
#include "engine/models/unet.h"
#include "engine/models/vae.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;

namespace {

const std::string kGolden = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/golden/";

HostTensor golden(const std::string& name) { return io::read_npy(kGolden + name + ".npy"); }

struct Tol {
  double fp32 = 1e-4, fp16 = 0;
};

// A storage dtype, and whether the graphs run on matrix units (the cooperative-matrix
// family: fp16 storage only, held to the fp16 tolerances; skipped where the device
// has none).
struct ModelCase {
  DType dt;
  bool coopmat = false;
};

class ModelTest : public VulkanTest, public ::testing::WithParamInterface<ModelCase> {
 protected:
  void SetUp() override {
    if (GetParam().coopmat) SKIP_WITHOUT_COOPMAT();
  }
  DType dt() const { return GetParam().dt; }
  std::string label() const { return std::string(dtype_name(dt())) + (GetParam().coopmat ? " on matrix units" : ""); }
  Runtime& rt() const { return GetParam().coopmat ? *coopmat_runtime() : runtime(); }
  // a graph takes its runtime's forms where those are for matrix units
  void prepare(Graph& g) const {
    if (GetParam().coopmat) g.set_kernels(rt().context().kernels());
  }
};

HostTensor run_unet(Runtime& rt, DType dt, const std::string& name) {
  HostTensor sample = golden("unet_" + name + "_sample"), t = golden("unet_" + name + "_t"), ctx = golden("unet_context");
  auto cfg = models::UNetConfig::parse(io::Config::load(kGolden + "unet/config.json"));
  models::Weights w(models::open_checkpoint(kGolden + "unet"), dt, "unet");
  Graph g(dt);
  if (rt.context().kernels().coopmat) g.set_kernels(rt.context().kernels());
  Value y = models::build_unet(g, w, cfg, g.input("sample", sample.shape, dt), g.input("t", t.shape),
                               g.input("ctx", ctx.shape, dt));
  w.check_all_used();
  g.mark_output(y, "out");
  return run(rt, g, {{"sample", sample}, {"t", t}, {"ctx", ctx}}, {"out"}).at("out");
}

}  // namespace

TEST_P(ModelTest, UNetMatchesDiffusers) {
  for (const char* name : {"8x8", "8x8_t1", "odd5x7"}) {
    HostTensor got = run_unet(rt(), dt(), name), want = golden(std::string("unet_") + name + "_out");
    Diff d = compare(got, want);
    // fp16 storage of every activation: stated tolerance 2e-2 of the output's range
    double tol = dt() == DType::f32 ? 1e-4 : 2e-2 * d.max_ref;
    EXPECT_LE(d.max_abs, tol) << "unet " << name << " " << label() << ": max abs error " << d.max_abs
                              << " (max |ref| " << d.max_ref << ")";
    std::printf("unet %-7s %s: max abs error %.3g (max |ref| %.3g)\n", name, label().c_str(), d.max_abs, d.max_ref);
  }
}

// One context [1, T, C] for the whole batch (how the pipeline passes the empty-text
// embedding): the same bits as that context repeated for each sample.
TEST_P(ModelTest, UNetSharedContextMatchesRepeatedContext) {
  HostTensor sample = golden("unet_8x8_sample"), t = golden("unet_8x8_t"), ctx = golden("unet_context");
  const int64_t B = sample.shape[0], per = ctx.shape[1] * ctx.shape[2];
  ASSERT_GT(B, 1);
  HostTensor one({1, ctx.shape[1], ctx.shape[2]}), each({B, ctx.shape[1], ctx.shape[2]});
  std::copy(ctx.data.begin(), ctx.data.begin() + per, one.data.begin());
  for (int64_t b = 0; b < B; ++b) std::copy(one.data.begin(), one.data.end(), each.data.begin() + b * per);
  auto cfg = models::UNetConfig::parse(io::Config::load(kGolden + "unet/config.json"));
  auto run_with = [&](const HostTensor& c) {
    models::Weights w(models::open_checkpoint(kGolden + "unet"), dt(), "unet");
    Graph g(dt());
    prepare(g);
    g.mark_output(models::build_unet(g, w, cfg, g.input("sample", sample.shape, dt()), g.input("t", t.shape),
                                     g.input("ctx", c.shape, dt())),
                  "out");
    return run(rt(), g, {{"sample", sample}, {"t", t}, {"ctx", c}}, {"out"}).at("out");
  };
  HostTensor shared = run_with(one), repeated = run_with(each);
  EXPECT_TRUE(shared.data == repeated.data) << dtype_name(dt());
  // and the context matters: the golden's second sample has its own
  EXPECT_FALSE(run_with(ctx).data == shared.data);
}

TEST_P(ModelTest, VaeEncodeMeanAndDecodeMatchDiffusers) {
  auto cfg = models::VaeConfig::parse(io::Config::load(kGolden + "vae/config.json"));
  for (const char* name : {"32x32", "odd24x40"}) {
    const std::string p = std::string("vae_") + name + "_";
    HostTensor image = golden(p + "image"), latent = golden(p + "latent");
    models::Weights w(models::open_checkpoint(kGolden + "vae"), dt(), "vae");
    Graph ge(dt()), gd(dt());
    prepare(ge);
    prepare(gd);
    ge.mark_output(models::build_vae_encoder(ge, w, cfg, ge.input("image", image.shape, dt())), "mean");
    gd.mark_output(models::build_vae_decoder(gd, w, cfg, gd.input("latent", latent.shape, dt())), "decoded");
    w.check_all_used();
    HostTensor mean = run(rt(), ge, {{"image", image}}, {"mean"}).at("mean");
    HostTensor decoded = run(rt(), gd, {{"latent", latent}}, {"decoded"}).at("decoded");
    for (auto [got, want, what] : {std::tuple{&mean, golden(p + "mean"), "encode mean"},
                                   std::tuple{&decoded, golden(p + "decoded"), "decode"}}) {
      Diff d = compare(*got, want);
      double tol = dt() == DType::f32 ? 1e-4 : 2e-2 * d.max_ref;
      EXPECT_LE(d.max_abs, tol) << "vae " << name << " " << what << " " << label() << ": max abs error "
                                << d.max_abs << " (max |ref| " << d.max_ref << ")";
      std::printf("vae %-8s %-11s %s: max abs error %.3g (max |ref| %.3g)\n", name, what, label().c_str(), d.max_abs,
                  d.max_ref);
    }
  }
}

INSTANTIATE_TEST_SUITE_P(Precision, ModelTest,
                         ::testing::Values(ModelCase{DType::f32}, ModelCase{DType::f16}, ModelCase{DType::f16, true}),
                         [](const auto& info) {
                           return std::string(dtype_name(info.param.dt)) + (info.param.coopmat ? "_coopmat" : "");
                         });

TEST(Checkpoints, BinAndSafetensorsHoldTheSameTensors) {
  auto st = io::open_safetensors(kGolden + "vae/diffusion_pytorch_model.safetensors");
  auto bin = io::open_torch(kGolden + "vae/diffusion_pytorch_model.bin");
  ASSERT_EQ(st->tensors().size(), bin->tensors().size());
  for (const auto& [key, t] : st->tensors()) {
    ASSERT_TRUE(bin->contains(key)) << key;
    EXPECT_EQ(bin->at(key).shape, t.shape) << key;
    EXPECT_EQ(bin->load(key), st->load(key)) << key;
  }
}

TEST(Checkpoints, ConfigThatDisagreesWithTheWeightsNamesKeyAndShapes) {
  nlohmann::json j = io::read_json(kGolden + "unet/config.json");
  j["cross_attention_dim"] = 48;
  auto cfg = models::UNetConfig::parse(io::Config(j, "edited config"));
  models::Weights w(models::open_checkpoint(kGolden + "unet"), DType::f32, "unet");
  Graph g;
  try {
    models::build_unet(g, w, cfg, g.input("s", {1, 12, 8, 8}), g.input("t", {1}), g.input("c", {1, 2, 48}));
    FAIL() << "expected a shape error";
  } catch (const Error& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("attn2.to_k.weight"), std::string::npos) << m;
    EXPECT_NE(m.find("has shape [32, 32]"), std::string::npos) << m;  // what the file holds
    EXPECT_NE(m.find("implies [32, 48]"), std::string::npos) << m;  // what the config implies
  }
}

TEST(Checkpoints, UnusedTensorsAreAnError) {
  auto cfg = models::VaeConfig::parse(io::Config::load(kGolden + "vae/config.json"));
  models::Weights w(models::open_checkpoint(kGolden + "vae"), DType::f32, "vae");
  Graph g;
  models::build_vae_encoder(g, w, cfg, g.input("x", {1, 3, 16, 16}));
  try {
    w.check_all_used();  // the decoder's tensors were never asked for
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("does not use"), std::string::npos) << e.what();
  }
}

// The model that ships (models/diffcalib-default, fp16 weights) against diffusers'
// fp32 outputs from the same weights (tools/train/shipped_golden.py): its VAE
// (changing channel counts, 16 groups, one resnet per block) and its U-Net (three
// levels, one resnet per block, per-level heads) exercise config paths the
// uniform golden model does not. DIFFCALIB_SHIPPED_MODEL / _GOLDEN override the
// folders (to check a model before it ships).
class ShippedModel : public VulkanTest {};

TEST_F(ShippedModel, MatchesDiffusers) {
  auto env = [](const char* name, const std::string& fallback) {
    const char* v = std::getenv(name);
    return v ? std::string(v) : fallback;
  };
  const std::string model = env("DIFFCALIB_SHIPPED_MODEL", std::string(DIFFCALIB_SOURCE_DIR) + "/models/diffcalib-default");
  const std::string gold = env("DIFFCALIB_SHIPPED_GOLDEN", kGolden + "shipped") + "/";
  auto npy = [&](const char* name) { return io::read_npy(gold + name + ".npy"); };
  auto vcfg = models::VaeConfig::parse(io::Config::load(model + "/vae/config.json"));
  auto ucfg = models::UNetConfig::parse(io::Config::load(model + "/unet/config.json"));
  {
    HostTensor image = npy("vae_image"), latent = npy("vae_latent");
    models::Weights w(models::open_checkpoint(model + "/vae"), DType::f32, "vae");
    Graph ge(DType::f32), gd(DType::f32);
    ge.mark_output(models::build_vae_encoder(ge, w, vcfg, ge.input("image", image.shape)), "mean");
    gd.mark_output(models::build_vae_decoder(gd, w, vcfg, gd.input("latent", latent.shape)), "decoded");
    w.check_all_used();
    expect_close(run(runtime(), ge, {{"image", image}}, {"mean"}).at("mean"), npy("vae_mean"), 0, 1e-4, "shipped VAE encode");
    expect_close(run(runtime(), gd, {{"latent", latent}}, {"decoded"}).at("decoded"), npy("vae_decoded"), 0, 3e-4,
                 "shipped VAE decode");
  }
  HostTensor sample = npy("unet_sample"), t = npy("unet_t"), ctx = npy("unet_context");
  models::Weights w(models::open_checkpoint(model + "/unet"), DType::f32, "unet");
  Graph g(DType::f32);
  g.mark_output(models::build_unet(g, w, ucfg, g.input("sample", sample.shape), g.input("t", t.shape), g.input("ctx", ctx.shape)),
                "out");
  w.check_all_used();
  expect_close(run(runtime(), g, {{"sample", sample}, {"t", t}, {"ctx", ctx}}, {"out"}).at("out"), npy("unet_out"), 0, 1e-4,
               "shipped U-Net");
}

// Every numeric field of a model folder's configs is range-checked before anything
// divides by it or narrows it: zero, negative, past 2^31 and past 2^63 (which JSON
// parsers keep as unsigned, and a cast would wrap into a valid value), and
// fractions where an integer belongs. Each refusal names the key and the file.
TEST(Configs, EveryNumericFieldIsRangeChecked) {
  const nlohmann::json unet = io::read_json(kGolden + "unet/config.json");
  const nlohmann::json vae = io::read_json(kGolden + "vae/config.json");
  const nlohmann::json sched = io::read_json(kGolden + "scheduler/scheduler_config.json");
  const std::vector<nlohmann::json> bad{0, -1, int64_t{1} << 31, int64_t{1} << 40, uint64_t{18446744073709551615u}, 2.5};
  auto refused = [](const std::function<void()>& parse, const std::string& key, const std::string& what) {
    try {
      parse();
      ADD_FAILURE() << key << " = " << what << " was accepted";
    } catch (const Error& e) {
      const std::string m = e.what();
      EXPECT_NE(m.find("'" + key + "'"), std::string::npos) << m;
      EXPECT_NE(m.find("edited/"), std::string::npos) << m;  // the file
    }
  };
  for (const char* key : {"norm_num_groups", "in_channels", "out_channels", "layers_per_block", "cross_attention_dim",
                          "block_out_channels", "attention_head_dim", "transformer_layers_per_block",
                          "conv_in_kernel"}) {
    for (const auto& v : bad) {
      nlohmann::json j = unet;
      j[key] = v;
      refused([&] { models::UNetConfig::parse(io::Config(j, "edited/unet/config.json")); }, key, v.dump());
    }
  }
  for (const char* key : {"norm_num_groups", "in_channels", "out_channels", "latent_channels", "layers_per_block",
                          "block_out_channels"}) {
    for (const auto& v : bad) {
      nlohmann::json j = vae;
      j[key] = v;
      refused([&] { models::VaeConfig::parse(io::Config(j, "edited/vae/config.json")); }, key, v.dump());
    }
  }
  for (const char* key : {"num_train_timesteps", "steps_offset"}) {
    for (const auto& v : std::vector<nlohmann::json>{-1, int64_t{1} << 40, uint64_t{18446744073709551615u}, 2.5}) {
      nlohmann::json j = sched;
      j[key] = v;
      refused([&] { diffusion::DdimScheduler::from_config(io::Config(j, "edited/scheduler_config.json")); }, key,
              v.dump());
    }
  }
  // numbers that must be finite and positive
  for (const auto& [key, v] : std::vector<std::pair<std::string, nlohmann::json>>{
           {"norm_eps", 0.0}, {"norm_eps", -1e-5}, {"norm_eps", 1e300}, {"freq_shift", 7.0}, {"mid_block_scale_factor", 0.0}}) {
    nlohmann::json j = unet;
    j[key] = v;
    refused([&] { models::UNetConfig::parse(io::Config(j, "edited/unet/config.json")); }, key, v.dump());
  }
  for (const auto& v : std::vector<nlohmann::json>{0.0, -0.18215, 1e300}) {
    nlohmann::json j = vae;
    j["scaling_factor"] = v;
    refused([&] { models::VaeConfig::parse(io::Config(j, "edited/vae/config.json")); }, "scaling_factor", v.dump());
  }
  for (const auto& [key, v] : std::vector<std::pair<std::string, nlohmann::json>>{
           {"beta_start", 0.0}, {"beta_end", -0.02}, {"beta_end", 1.5}}) {
    nlohmann::json j = sched;
    j[key] = v;
    refused([&] { diffusion::DdimScheduler::from_config(io::Config(j, "edited/scheduler_config.json")); }, key, v.dump());
  }
  // relations between fields: channels that do not split into the groups
  nlohmann::json j = unet;
  j["norm_num_groups"] = 3;
  refused([&] { models::UNetConfig::parse(io::Config(j, "edited/unet/config.json")); }, "norm_num_groups", "3");
  // the golden configs themselves still parse
  EXPECT_NO_THROW(models::UNetConfig::parse(io::Config(unet, "unet")));
  EXPECT_NO_THROW(models::VaeConfig::parse(io::Config(vae, "vae")));
  EXPECT_NO_THROW(diffusion::DdimScheduler::from_config(io::Config(sched, "scheduler")));
}
