// The library API an embedding tool calls (calib/calibrator.h): the reference's
// maps through it, its progress reports, cancellation, shared cameras, and the
// files it writes.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <filesystem>
#include <cstring>
#include <fstream>
#include <iterator>
#include <thread>
#include <vector>

#include "calib/c_api.h"
#include "calib/calibrator.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;
namespace fs = std::filesystem;

namespace {

const std::string kGolden = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/golden/";

// The golden pipeline's settings (tools/golden): 64x48, 3 members, 4 steps, its noise.
calib::CalibrateOptions golden_options() {
  calib::CalibrateOptions o;
  o.processing_width = 64, o.processing_height = 48;
  o.ensemble = 3;
  o.steps = 4;
  o.noise = io::read_npy(kGolden + "pipeline_best_noise.npy");
  return o;
}

calib::CalibratorOptions golden_model() {
  calib::CalibratorOptions o;
  o.model = kGolden;
  return o;
}

struct Event {
  diffusion::Progress::Stage stage;
  int64_t done, total;
  bool operator==(const Event& e) const { return stage == e.stage && done == e.done && total == e.total; }
};

class CalibratorTest : public VulkanTest {};

}  // namespace

TEST_F(CalibratorTest, ReproducesTheReferenceThroughTheApi) {
  calib::Calibrator cal(runtime(), golden_model());
  const calib::Calibration c = cal.calibrate_file(kGolden + "pipeline_image.ppm", golden_options());
  expect_close(c.run.incident, io::read_npy(kGolden + "pipeline_best_incident.npy"), 0, 1e-4, "incident");
  expect_close(c.run.depth, io::read_npy(kGolden + "pipeline_best_depth.npy"), 0, 1e-4, "depth");
  // the intrinsics are the solver's on that map, rescaled to the image
  const calib::Solution s = calib::solve_4dof(c.run.incident, calib::solver_options(false, c.aspect));
  EXPECT_EQ(c.solution.k.fx, s.k.fx);
  EXPECT_NEAR(c.k.fx, s.k.fx * static_cast<double>(c.image.width) / static_cast<double>(c.region.width), 1e-9);
  EXPECT_EQ(c.image.width, 64);
  EXPECT_EQ(c.source, kGolden + "pipeline_image.ppm");
  EXPECT_GT(c.fx_std, 0.0);  // three members, three different maps
  EXPECT_TRUE(c.run.member_incident.empty());  // dropped once the spread is known, unless kept
  calib::CalibrateOptions keep = golden_options();
  keep.keep_member_maps = true;
  EXPECT_EQ(cal.calibrate_file(kGolden + "pipeline_image.ppm", keep).run.member_incident.size(), 3u);
  const nlohmann::json j = c.intrinsics_json();
  EXPECT_EQ(j["fx"].get<double>(), c.k.fx);
  EXPECT_TRUE(j["seed"].is_null());  // the noise came from a file
  EXPECT_EQ(j["ensemble"]["members"], 3);
}

TEST_F(CalibratorTest, ReportsEveryStageInOrder) {
  calib::Calibrator cal(runtime(), golden_model());
  calib::CalibrateOptions o = golden_options();
  o.max_batch = 2;  // members 0-1, then 2: two runs of 4 steps
  std::vector<Event> events;
  cal.calibrate_file(kGolden + "pipeline_image.ppm", o, [&](const diffusion::Progress& p) {
    events.push_back({p.stage, p.done, p.total});
    return true;
  });
  using S = diffusion::Progress::Stage;
  const std::vector<Event> want = {{S::encode, 1, 1},    {S::denoise, 2, 12},  {S::denoise, 4, 12}, {S::denoise, 6, 12},
                                   {S::denoise, 8, 12},  {S::denoise, 9, 12},  {S::denoise, 10, 12}, {S::denoise, 11, 12},
                                   {S::denoise, 12, 12}, {S::decode, 1, 3},    {S::decode, 2, 3},   {S::decode, 3, 3}};
  ASSERT_EQ(events.size(), want.size());
  for (size_t i = 0; i < want.size(); ++i)
    EXPECT_TRUE(events[i] == want[i]) << "event " << i << ": " << diffusion::stage_name(events[i].stage) << " "
                                      << events[i].done << "/" << events[i].total;
}

TEST_F(CalibratorTest, CancelStopsTheRunAndLeavesTheCalibratorUsable) {
  calib::Calibrator cal(runtime(), golden_model());
  const calib::CalibrateOptions o = golden_options();
  int calls = 0;
  EXPECT_THROW(cal.calibrate_file(kGolden + "pipeline_image.ppm", o,
                                  [&](const diffusion::Progress& p) {
                                    ++calls;
                                    return !(p.stage == diffusion::Progress::Stage::denoise && p.done >= 3);
                                  }),
               Cancelled);
  EXPECT_EQ(calls, 2);  // the encode, then the first U-Net call (all 3 members): no further work
  // the next image runs as on a fresh calibrator
  const calib::Calibration after = cal.calibrate_file(kGolden + "pipeline_image.ppm", o);
  calib::Calibrator fresh(runtime(), golden_model());
  const calib::Calibration want = fresh.calibrate_file(kGolden + "pipeline_image.ppm", o);
  EXPECT_EQ(after.run.incident.data, want.run.incident.data);
  EXPECT_EQ(after.k.fx, want.k.fx);
}

TEST_F(CalibratorTest, SharedCameraPoolsTheMapsAndRefusesMixedSizes) {
  calib::Calibrator cal(runtime(), golden_model());
  calib::CalibrateOptions o;
  o.processing_width = 64, o.processing_height = 48;
  o.ensemble = 2;
  o.steps = 2;
  const io::LoadedImage img = io::load_image(kGolden + "pipeline_image.ppm", 100000000);
  io::LoadedImage flipped = img;  // another view: the same camera, mirrored pixels
  for (int64_t c = 0; c < 3; ++c)
    for (int64_t y = 0; y < img.height; ++y)
      for (int64_t x = 0; x < img.width; ++x)
        flipped.rgb.data[static_cast<size_t>((c * img.height + y) * img.width + x)] =
            img.rgb.data[static_cast<size_t>((c * img.height + y) * img.width + (img.width - 1 - x))];
  const std::vector<calib::Calibration> both = cal.calibrate_shared({img, flipped}, o);
  ASSERT_EQ(both.size(), 2u);
  EXPECT_EQ(both[0].k.fx, both[1].k.fx);
  EXPECT_EQ(both[0].k.cy, both[1].k.cy);
  EXPECT_TRUE(both[0].shared && both[1].shared);
  const calib::Solution pooled = calib::solve_4dof(std::vector<HostTensor>{both[0].run.incident, both[1].run.incident},
                                                   calib::solver_options(false, both[0].aspect));
  EXPECT_EQ(both[0].solution.k.fx, pooled.k.fx);
  EXPECT_TRUE(both[0].intrinsics_json()["shared"].get<bool>());

  io::LoadedImage small = img;
  small.rgb = io::resize_image(img.rgb, 32, 24);
  small.width = 32, small.height = 24;
  try {
    cal.calibrate_shared({img, small}, o);
    ADD_FAILURE() << "mixed sizes were accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("one camera means one image size"), std::string::npos) << e.what();
  }
}

TEST_F(CalibratorTest, BadRequestsAreErrorsBeforeAnythingRuns) {
  calib::Calibrator cal(runtime(), golden_model());
  calib::CalibrateOptions o;
  o.processing_width = 60, o.processing_height = 48;  // not a multiple of the VAE's 8
  int calls = 0;
  auto count = [&](const diffusion::Progress&) { return ++calls > 0; };
  const io::LoadedImage img = io::load_image(kGolden + "pipeline_image.ppm", 100000000);
  EXPECT_THROW(cal.calibrate(img, o, count), Error);
  o.processing_width = 64;
  io::LoadedImage wrong = img;
  wrong.width = 10;  // says 10 wide, holds 64
  EXPECT_THROW(cal.calibrate(wrong, o, count), Error);
  o.ensemble = 0;
  EXPECT_THROW(cal.calibrate(img, o, count), Error);
  EXPECT_EQ(calls, 0);
}

TEST_F(CalibratorTest, WritesTheCommandLinesFiles) {
  calib::Calibrator cal(runtime(), golden_model());
  const calib::Calibration c = cal.calibrate_file(kGolden + "pipeline_image.ppm", golden_options());
  const fs::path out = fs::temp_directory_path() / "diffcalib-test-calibrator-write";
  fs::remove_all(out);
  const nlohmann::json written = c.write(out.string());
  for (const char* f : {"intrinsics.json", "incident.npy", "depth.npy", "incident.exr", "depth.exr", "incident.png",
                        "depth.png", "cameras.txt", "points.ply", "scene.glb"})
    EXPECT_TRUE(fs::exists(out / f)) << f;
  std::ifstream in(out / "intrinsics.json");
  nlohmann::json j = nlohmann::json::parse(in);
  EXPECT_EQ(j, written);
  // it records every other file's size, which --resume checks
  ASSERT_EQ(j["files"].size(), 9u);
  for (const auto& [name, bytes] : j["files"].items()) EXPECT_EQ(bytes.get<uint64_t>(), fs::file_size(out / name)) << name;
  j.erase("files");
  EXPECT_EQ(j, c.intrinsics_json());
  EXPECT_EQ(io::read_npy((out / "incident.npy").string()).data, c.run.incident.data);
  // points() is the cloud of points.ply: a binary PLY whose vertex records follow "end_header\n"
  const calib::PointCloud pc = c.points();
  ASSERT_EQ(pc.size(), static_cast<size_t>(c.region.width * c.region.height));
  std::ifstream ply(out / "points.ply", std::ios::binary);
  const std::string bytes((std::istreambuf_iterator<char>(ply)), {});
  const size_t body = bytes.find("end_header\n") + 11;
  ASSERT_EQ(bytes.size() - body, pc.size() * 15);  // 3 floats + 3 bytes a point
  for (size_t i : {size_t{0}, pc.size() / 2, pc.size() - 1}) {
    float xyz[3];
    std::memcpy(xyz, bytes.data() + body + i * 15, sizeof xyz);
    EXPECT_EQ(xyz[0], pc.xyz[i * 3]) << i;
    EXPECT_EQ(xyz[2], pc.xyz[i * 3 + 2]) << i;
  }
  fs::remove_all(out);
}

TEST_F(CalibratorTest, ThreadsWithTheirOwnCalibratorsOnOneRuntimeAgree) {
  calib::CalibrateOptions o = golden_options();
  calib::Calibrator alone(runtime(), golden_model());
  const calib::Calibration want = alone.calibrate_file(kGolden + "pipeline_image.ppm", o);
  std::vector<calib::Calibration> got(3);
  std::vector<std::string> errors(3);
  std::vector<std::thread> threads;
  for (size_t t = 0; t < got.size(); ++t)
    threads.emplace_back([&, t] {
      try {
        calib::Calibrator cal(runtime(), golden_model());
        got[t] = cal.calibrate_file(kGolden + "pipeline_image.ppm", o);
      } catch (const std::exception& e) {
        errors[t] = e.what();
      }
    });
  for (auto& th : threads) th.join();
  for (size_t t = 0; t < got.size(); ++t) {
    EXPECT_EQ(errors[t], "") << "thread " << t;
    EXPECT_EQ(got[t].run.incident.data, want.run.incident.data) << "thread " << t;
    EXPECT_EQ(got[t].k.fx, want.k.fx) << "thread " << t;
  }
}

TEST_F(CalibratorTest, ThreadsWritingIntoOneFolderStageApart) {
  calib::Calibrator cal(runtime(), golden_model());
  const calib::Calibration c = cal.calibrate_file(kGolden + "pipeline_image.ppm", golden_options());
  const fs::path dir = fs::temp_directory_path() / "diffcalib-test-calibrator-threads";
  fs::remove_all(dir);
  std::vector<std::string> errors(4);
  std::vector<std::thread> threads;
  for (size_t t = 0; t < errors.size(); ++t)
    threads.emplace_back([&, t] {
      try {
        for (int i = 0; i < 5; ++i) c.write(dir.string());
      } catch (const std::exception& e) {
        errors[t] = e.what();
      }
    });
  for (auto& th : threads) th.join();
  for (size_t t = 0; t < errors.size(); ++t) EXPECT_EQ(errors[t], "") << "thread " << t;
  std::ifstream in(dir / "intrinsics.json");
  nlohmann::json j = nlohmann::json::parse(in);
  j.erase("files");
  EXPECT_EQ(j, c.intrinsics_json());
  for (const auto& e : fs::directory_iterator(dir))
    EXPECT_EQ(e.path().filename().string().rfind(".diffcalib-partial", 0), std::string::npos) << "left behind: " << e.path();
  fs::remove_all(dir);
}

TEST_F(CalibratorTest, CApiGivesTheCalibratorsResults) {
  calib::CalibrateOptions o;
  o.processing_width = 64, o.processing_height = 48;
  o.ensemble = 2;
  o.steps = 3;
  o.solver = calib::SolverKind::one_dof;
  calib::Calibrator cal(runtime(), golden_model());
  const calib::Calibration want = cal.calibrate_file(kGolden + "pipeline_image.ppm", o);

  diffcalib_open_options oo{};
  oo.model = kGolden.c_str();
  char err[256];
  diffcalib_calibrator* h = diffcalib_open(&oo, err, sizeof err);
  ASSERT_NE(h, nullptr) << err;
  diffcalib_run_options ro;
  diffcalib_run_options_default(&ro);
  ro.processing_width = 64, ro.processing_height = 48, ro.ensemble = 2, ro.steps = 3, ro.one_dof = 1;
  diffcalib_result r{};
  ASSERT_EQ(diffcalib_calibrate_file(h, (kGolden + "pipeline_image.ppm").c_str(), &ro, nullptr, nullptr, &r, err, sizeof err),
            DIFFCALIB_OK)
      << err;
  EXPECT_EQ(r.fx, want.k.fx);
  EXPECT_EQ(r.fy, want.k.fy);
  EXPECT_EQ(r.cx, want.k.cx);
  EXPECT_EQ(r.cy, want.k.cy);
  EXPECT_EQ(r.fx_std, want.fx_std);
  std::vector<float> incident(static_cast<size_t>(r.map_width * r.map_height * 3)), depth(static_cast<size_t>(r.map_width * r.map_height));
  ASSERT_EQ(diffcalib_last_maps(h, incident.data(), incident.size(), depth.data(), depth.size(), err, sizeof err), DIFFCALIB_OK);
  EXPECT_EQ(incident, want.run.incident.data);
  EXPECT_EQ(depth, want.run.depth.data);

  // the same pixels handed over interleaved
  const io::LoadedImage img = io::load_image(kGolden + "pipeline_image.ppm", 100000000);
  std::vector<float> rgb(static_cast<size_t>(img.width * img.height * 3));
  for (int64_t p = 0; p < img.width * img.height; ++p)
    for (int64_t c = 0; c < 3; ++c) rgb[static_cast<size_t>(p * 3 + c)] = img.rgb.data[static_cast<size_t>(c * img.width * img.height + p)];
  diffcalib_result q{};
  ASSERT_EQ(diffcalib_calibrate_rgb(h, rgb.data(), img.width, img.height, &ro, nullptr, nullptr, &q, err, sizeof err), DIFFCALIB_OK)
      << err;
  EXPECT_EQ(q.fx, want.k.fx);
  EXPECT_EQ(q.cy, want.k.cy);
  diffcalib_close(h);
}
