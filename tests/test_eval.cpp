// The synthetic-scene generator (its ground truth agrees with its cameras), the
// eval metrics (against hand-computed values and brute force), the MonoCalib HDF5
// reader (including malformed files), and `diffcalib eval` end to end on a tiny
// dataset whose answers are known.
#include <gtest/gtest.h>
#include <hdf5.h>
#include <nlohmann/json.hpp>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>

#include "calib/solver.h"
#include "engine/error.h"
#include "engine/io/image.h"
#include "eval/hdf5.h"
#include "eval/metrics.h"
#include "engine/io/npy.h"
#include "synth/scene.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;
namespace fs = std::filesystem;

namespace {

synth::SampleOptions small_options(int long_side = 64) {
  synth::SampleOptions o;
  o.long_side = long_side;
  o.samples_per_axis = 1;
  return o;
}

calib::Intrinsics intrinsics_of(const synth::PinholeCamera& c) {
  calib::Intrinsics k;
  k.fx = c.fx, k.fy = c.fy, k.cx = c.cx, k.cy = c.cy, k.width = c.width, k.height = c.height;
  return k;
}

// ------------------------------------------------------------------ generator

TEST(Synth, SameSeedSameBytesOtherSeedOtherScene) {
  const synth::Sample a = synth::render_sample(11, small_options()), b = synth::render_sample(11, small_options());
  const synth::Sample c = synth::render_sample(12, small_options());
  EXPECT_EQ(a.rgb, b.rgb);
  EXPECT_EQ(a.depth, b.depth);
  EXPECT_EQ(a.camera.fx, b.camera.fx);
  EXPECT_NE(a.rgb, c.rgb);
}

TEST(Synth, CamerasCoverTheStatedRanges) {
  int non_square = 0, off_centre = 0, rooms = 0, streets = 0;
  double fov_min = 1e9, fov_max = 0;
  for (uint64_t seed = 0; seed < 60; ++seed) {
    synth::SampleOptions o = small_options(32);
    const synth::Sample s = synth::render_sample(seed, o);
    const auto& c = s.camera;
    const double long_side = std::max(c.width, c.height);
    const double fov = 2 * std::atan(0.5 * long_side / c.fx) * 180 / 3.14159265358979;
    fov_min = std::min(fov_min, fov), fov_max = std::max(fov_max, fov);
    non_square += std::abs(c.fy / c.fx - 1) > 1e-3;
    off_centre += std::abs(c.cx / c.width - 0.5) > 0.01 || std::abs(c.cy / c.height - 0.5) > 0.01;
    (s.kind == synth::SceneKind::room ? rooms : streets)++;
    for (float d : s.depth) ASSERT_TRUE(std::isfinite(d) && d > 0) << "seed " << seed;
    for (float v : s.rgb) ASSERT_TRUE(v >= 0 && v <= 1);
  }
  EXPECT_GE(fov_min, 40.0 - 1e-9);
  EXPECT_LE(fov_max, 100.0 + 1e-9);
  EXPECT_GT(fov_max - fov_min, 35.0);
  EXPECT_GT(non_square, 10);
  EXPECT_GT(off_centre, 40);
  EXPECT_GT(rooms, 10);
  EXPECT_GT(streets, 10);
}

// A dataset's samples use consecutive seeds, so those must draw unrelated
// numbers: a generator seeded as state = seed * increment gives seed s + 1 the
// stream of seed s shifted by one draw, and about one neighbour in ten then
// shared its principal point and most of its scene.
TEST(Synth, NeighbouringSeedsShareNoDraws) {
  std::set<double> values;
  int drawn = 0;
  for (uint64_t seed = 1000003; seed < 1000003 + 48; ++seed) {
    const synth::Sample s = synth::render_sample(seed, small_options(16));
    for (double v : {s.camera.fx, s.camera.cx, s.camera.cy, s.position[0], s.position[2]}) values.insert(v), ++drawn;
  }
  EXPECT_EQ(values.size(), static_cast<size_t>(drawn));
}

TEST(Synth, IncidentMapIsTheCamerasRays) {
  const synth::Sample s = synth::render_sample(5, small_options(96));
  const auto& c = s.camera;
  for (int j = 0; j < c.height; j += 7)
    for (int i = 0; i < c.width; i += 5) {
      const double x = (i + 0.5 - c.cx) / c.fx, y = (j + 0.5 - c.cy) / c.fy, n = std::sqrt(x * x + y * y + 1);
      const float* v = &s.incident[(static_cast<size_t>(j) * c.width + i) * 3];
      ASSERT_NEAR(v[0], x / n, 1e-6);
      ASSERT_NEAR(v[1], y / n, 1e-6);
      ASSERT_NEAR(v[2], 1 / n, 1e-6);
    }
  // and the solver reads the camera back from it
  const calib::Solution sol = calib::solve_4dof(HostTensor({c.height, c.width, 3}, s.incident));
  EXPECT_NEAR(sol.k.fx / c.fx, 1.0, 1e-5);
  EXPECT_NEAR(sol.k.fy / c.fy, 1.0, 1e-5);
  EXPECT_NEAR(sol.k.cx, c.cx, 1e-3);
  EXPECT_NEAR(sol.k.cy, c.cy, 1e-3);
}

// Depth back-projected with the camera's K and pose lands on the scene's planes:
// over a set of scenes, a large share of the pixels is exactly on the ground /
// floor (world y = 0).
// Depth measured along the ray instead of the optical axis, or a K other than the
// one reported, moves those points off the plane.
TEST(Synth, DepthBackProjectsOntoTheGround) {
  int64_t pixels = 0, on_ground = 0, with_wrong_k = 0;
  auto ground_hits = [](const synth::Sample& s, double focal_scale) {
    const auto& c = s.camera;
    int64_t n = 0;
    for (int j = 0; j < c.height; ++j)
      for (int i = 0; i < c.width; ++i) {
        const double z = s.depth[static_cast<size_t>(j) * c.width + i];
        const double xc = (i + 0.5 - c.cx) / (focal_scale * c.fx) * z, yc = (j + 0.5 - c.cy) / (focal_scale * c.fy) * z;
        const double y_world = s.rotation[3] * xc + s.rotation[4] * yc + s.rotation[5] * z + s.position[1];
        n += std::abs(y_world) < 1e-6 * std::max(1.0, z);
      }
    return n;
  };
  for (uint64_t seed = 0; seed < 16; ++seed) {
    const synth::Sample s = synth::render_sample(seed, small_options(64));
    const int64_t right = ground_hits(s, 1.0), wrong = ground_hits(s, 1.05);
    EXPECT_LE(wrong, right) << "seed " << seed;
    pixels += static_cast<int64_t>(s.depth.size());
    on_ground += right;
    with_wrong_k += wrong;
  }
  EXPECT_GT(static_cast<double>(on_ground) / static_cast<double>(pixels), 0.10);
  EXPECT_LT(with_wrong_k, on_ground / 10);
}

// ------------------------------------------------------------------ metrics

TEST(Metrics, FocalAndPrincipalPointErrors) {
  calib::Intrinsics t{500, 400, 320, 240, 640, 480}, e{550, 380, 300, 250, 640, 480};
  EXPECT_DOUBLE_EQ(eval::focal_error(e, t), 0.1);                  // max(50/500, 20/400)
  EXPECT_DOUBLE_EQ(eval::principal_point_error(e, t), 2.0 * 20 / 640);  // max(40/640, 20/480)
  EXPECT_DOUBLE_EQ(eval::focal_error(t, t), 0.0);
}

TEST(Metrics, ScaleShiftFitRecoversAnAffineMap) {
  std::vector<float> p{0.1f, 0.5f, 0.9f, 0.3f, 0.7f}, t;
  for (float v : p) t.push_back(3.0f * v + 2.0f);
  std::vector<uint8_t> valid{1, 1, 1, 1, 0};
  t[4] = 1000;  // invalid pixels do not count
  const eval::AffineFit fit = eval::fit_scale_shift(p, t, valid);
  EXPECT_NEAR(fit.scale, 3.0, 1e-6);
  EXPECT_NEAR(fit.shift, 2.0, 1e-6);
  EXPECT_EQ(fit.pixels, 4);
}

TEST(Metrics, NearestNeighbourMatchesBruteForce) {
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> u(-5, 5);
  std::vector<Eigen::Vector3d> points(2000);
  for (auto& p : points) p = {u(rng), u(rng), u(rng)};
  const eval::PointIndex index(points);
  for (int q = 0; q < 200; ++q) {
    const Eigen::Vector3d x{u(rng), u(rng), u(rng)};
    double best = 1e300;
    for (const auto& p : points) best = std::min(best, (p - x).norm());
    ASSERT_DOUBLE_EQ(index.nearest_distance(x), best);
  }
}

TEST(Metrics, ChamferAndFScoreOfKnownClouds) {
  std::vector<Eigen::Vector3d> grid;
  for (int i = 0; i < 10; ++i)
    for (int j = 0; j < 10; ++j) grid.emplace_back(i, j, 5.0);  // 1 m spacing
  const eval::CloudScore same = eval::compare_clouds(grid, grid, 0.05);
  EXPECT_DOUBLE_EQ(same.chamfer_l1, 0.0);
  EXPECT_DOUBLE_EQ(same.f_score, 1.0);
  auto shifted = [&](double dz) {
    std::vector<Eigen::Vector3d> s = grid;
    for (auto& p : s) p.z() += dz;
    return s;
  };
  const eval::CloudScore near = eval::compare_clouds(shifted(0.03), grid, 0.05);
  EXPECT_NEAR(near.chamfer_l1, 0.03, 1e-12);
  EXPECT_DOUBLE_EQ(near.f_score, 1.0);
  const eval::CloudScore far = eval::compare_clouds(shifted(0.2), grid, 0.05);
  EXPECT_NEAR(far.chamfer_l1, 0.2, 1e-12);
  EXPECT_DOUBLE_EQ(far.f_score, 0.0);
  // half the predicted points far off: precision 1/2, recall 1 -> F = 2/3
  std::vector<Eigen::Vector3d> half = grid;
  for (size_t i = 0; i < grid.size(); ++i) half.push_back(grid[i] + Eigen::Vector3d(0, 0, 100));
  const eval::CloudScore h = eval::compare_clouds(half, grid, 0.05);
  EXPECT_DOUBLE_EQ(h.precision, 0.5);
  EXPECT_DOUBLE_EQ(h.recall, 1.0);
  EXPECT_NEAR(h.f_score, 2.0 / 3.0, 1e-12);
  EXPECT_NEAR(h.chamfer_l1, 0.5 * (0.5 * 100 + 0.0), 1e-9);
}

// ------------------------------------------------------------------ HDF5

// Writes a MonoCalib-style file: one group per sample with color (uint8 bytes),
// intrinsic (3x3 double) and optionally depth (float [H, W]).
struct H5Sample {
  std::string group;
  std::vector<uint8_t> color;
  std::vector<double> K;
  std::vector<float> depth;
  hsize_t h = 0, w = 0;
};

void write_h5(const fs::path& path, const std::vector<H5Sample>& samples) {
  hid_t file = H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT);
  ASSERT_GE(file, 0);
  for (const auto& s : samples) {
    hid_t group = s.group == "/" ? H5Gopen2(file, "/", H5P_DEFAULT) : H5Gcreate2(file, s.group.c_str(), H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    auto put = [&](const char* name, hid_t type, hid_t mem_type, std::vector<hsize_t> dims, const void* data) {
      hid_t space = H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr);
      hid_t set = H5Dcreate2(group, name, type, space, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
      H5Dwrite(set, mem_type, H5S_ALL, H5S_ALL, H5P_DEFAULT, data);
      H5Dclose(set);
      H5Sclose(space);
    };
    if (!s.color.empty()) put("color", H5T_STD_U8LE, H5T_NATIVE_UCHAR, {s.color.size()}, s.color.data());
    if (!s.K.empty()) {
      std::vector<hsize_t> dims = s.K.size() == 9 ? std::vector<hsize_t>{3, 3} : std::vector<hsize_t>{s.K.size()};
      put("intrinsic", H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, dims, s.K.data());
    }
    if (!s.depth.empty()) put("depth", H5T_IEEE_F32LE, H5T_NATIVE_FLOAT, {s.h, s.w}, s.depth.data());
    H5Gclose(group);
  }
  H5Fclose(file);
}

std::vector<uint8_t> file_bytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(f), {}};
}

class MonoCalibFile : public TempDirTest {};

TEST_F(MonoCalibFile, ListsAndReadsSamples) {
  const std::vector<uint8_t> bytes{0x89, 'P', 'N', 'G', 1, 2, 3};
  write_h5(dir_ / "a.h5", {{"/scene_b", bytes, {100, 0, 32, 0, 110, 24, 0, 0, 1}, {1, 2, 3, 4, 5, 6}, 2, 3},
                           {"/scene_a", bytes, {200, 0, 16, 0, 210, 12, 0, 0, 1}, {}, 0, 0}});
  const auto groups = eval::list_monocalib_samples((dir_ / "a.h5").string());
  ASSERT_EQ(groups, (std::vector<std::string>{"/scene_a", "/scene_b"}));
  const eval::MonoCalibSample b = eval::read_monocalib_sample((dir_ / "a.h5").string(), "/scene_b");
  EXPECT_EQ(b.color, bytes);
  EXPECT_DOUBLE_EQ(b.K[0], 100);
  EXPECT_DOUBLE_EQ(b.K[4], 110);
  EXPECT_DOUBLE_EQ(b.K[2], 32);
  EXPECT_DOUBLE_EQ(b.K[5], 24);
  ASSERT_EQ(b.depth.shape, (Shape{2, 3}));
  EXPECT_EQ(b.depth.data[5], 6.0f);
  EXPECT_TRUE(eval::read_monocalib_sample((dir_ / "a.h5").string(), "/scene_a").depth.data.empty());
  // one sample at the root
  write_h5(dir_ / "root.h5", {{"/", bytes, {100, 0, 32, 0, 110, 24, 0, 0, 1}, {}, 0, 0}});
  EXPECT_EQ(eval::list_monocalib_samples((dir_ / "root.h5").string()), (std::vector<std::string>{"/"}));
}

TEST_F(MonoCalibFile, RefusesMalformedFiles) {
  auto refused = [&](const fs::path& p, const std::string& group, const std::string& want) {
    try {
      eval::read_monocalib_sample(p.string(), group);
      ADD_FAILURE() << "accepted " << p << " " << group;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(want), std::string::npos) << e.what();
    }
  };
  std::ofstream(dir_ / "text.h5") << "not hdf5";
  EXPECT_THROW(eval::list_monocalib_samples((dir_ / "text.h5").string()), Error);
  const std::vector<uint8_t> bytes{1, 2, 3};
  write_h5(dir_ / "bad.h5", {{"/k6", bytes, {1, 2, 3, 4, 5, 6}, {}, 0, 0},
                             {"/negative", bytes, {-100, 0, 1, 0, 100, 1, 0, 0, 1}, {}, 0, 0},
                             {"/nan", bytes, {NAN, 0, 1, 0, 100, 1, 0, 0, 1}, {}, 0, 0},
                             {"/nocolor", {}, {100, 0, 1, 0, 100, 1, 0, 0, 1}, {}, 0, 0}});
  refused(dir_ / "bad.h5", "/k6", "3x3");
  refused(dir_ / "bad.h5", "/negative", "focal");
  refused(dir_ / "bad.h5", "/nan", "non-finite");
  refused(dir_ / "bad.h5", "/nocolor", "not a dataset");
  // groups without both datasets are not samples
  EXPECT_EQ(eval::list_monocalib_samples((dir_ / "bad.h5").string()), (std::vector<std::string>{"/k6", "/nan", "/negative"}));
}

// ------------------------------------------------------------------ diffcalib eval

class EvalCli : public TempDirTest {
 protected:
  // A two-image dataset (folder + cameras.json, and the same as an HDF5 file) and
  // predictions with known errors: image 000000 exact, image 000001 with
  // fx x 1.1, fy x 0.95 and cx + 4 px. Depth predictions are an affine map of the
  // ground truth, so after the scale/shift fit the exact camera's cloud matches.
  void SetUp() override {
    TempDirTest::SetUp();
    nlohmann::json cameras;
    fs::create_directories(dir_ / "data");
    std::vector<H5Sample> h5;
    for (int n = 0; n < 2; ++n) {
      const synth::Sample s = synth::render_sample(40 + n, small_options(48));
      const auto& c = s.camera;
      const std::string stem = "00000" + std::to_string(n);
      io::write_image((dir_ / "data" / (stem + ".png")).string(), HostTensor({c.height, c.width, 3}, s.rgb));
      io::write_npy((dir_ / "data" / (stem + ".depth.npy")).string(), HostTensor({c.height, c.width}, s.depth));
      cameras[stem + ".png"] = {{"fx", c.fx}, {"fy", c.fy}, {"cx", c.cx}, {"cy", c.cy}, {"width", c.width},
                                {"height", c.height}, {"depth", stem + ".depth.npy"}};
      truth_.push_back(intrinsics_of(c));
      calib::Intrinsics predicted = truth_.back();
      if (n == 1) predicted.fx *= 1.1, predicted.fy *= 0.95, predicted.cx += 4;
      // predictions at a square "processing size", as calibrate writes them
      const calib::Intrinsics at_processing = predicted.rescaled(40, 40);
      for (const fs::path& pred : {dir_ / "pred" / stem, dir_ / "pred_h5" / ("set_" + stem)}) {
        fs::create_directories(pred);
        io::write_npy((pred / "incident.npy").string(), calib::incident_map(at_processing));
        HostTensor depth({c.height, c.width});
        for (size_t i = 0; i < s.depth.size(); ++i) depth.data[i] = 0.25f * s.depth[i] - 0.5f;
        io::write_npy((pred / "depth.npy").string(), depth);
      }
      H5Sample hs{"/" + stem, file_bytes(dir_ / "data" / (stem + ".png")), {c.fx, 0, c.cx, 0, c.fy, c.cy, 0, 0, 1}, s.depth,
                  static_cast<hsize_t>(c.height), static_cast<hsize_t>(c.width)};
      h5.push_back(hs);
    }
    std::ofstream(dir_ / "data" / "cameras.json") << cameras.dump();
    write_h5(dir_ / "set.h5", h5);
  }

  nlohmann::json run_eval(const std::string& dataset, const std::string& predictions) {
    const CliRun r = run_command(std::string(DIFFCALIB_BINARY) + " eval " + dataset + " --predictions " + predictions +
                                 " --quiet --out " + (dir_ / "out").string());
    EXPECT_EQ(r.code, 0) << r.err;
    std::ifstream f(dir_ / "out" / "eval.json");
    nlohmann::json j = nlohmann::json::parse(f, nullptr, false);
    EXPECT_FALSE(j.is_discarded());
    EXPECT_TRUE(fs::exists(dir_ / "out" / "report.html"));
    EXPECT_NE(r.out.find("4dof"), std::string::npos) << r.out;
    return j;
  }

  void expect_known_answers(const nlohmann::json& j) {
    ASSERT_EQ(j["datasets"].size(), 1u);
    const nlohmann::json& d = j["datasets"][0];
    ASSERT_EQ(d["images"], 2);
    const double e_b1 = 2.0 * 4 / static_cast<double>(truth_[1].width);
    EXPECT_NEAR(d["samples"][0]["4dof"]["e_f"].get<double>(), 0.0, 1e-5);
    EXPECT_NEAR(d["samples"][1]["4dof"]["e_f"].get<double>(), 0.1, 1e-5);
    EXPECT_NEAR(d["samples"][1]["4dof"]["e_b"].get<double>(), e_b1, 1e-4);
    EXPECT_NEAR(d["metrics"]["4dof"]["e_f_mean"].get<double>(), 0.05, 1e-5);
    EXPECT_NEAR(d["metrics"]["4dof"]["e_f_median"].get<double>(), 0.05, 1e-5);
    EXPECT_NEAR(d["metrics"]["4dof"]["e_b_mean"].get<double>(), e_b1 / 2, 1e-4);
    // the exact camera reconstructs its cloud exactly; the wrong one does not
    EXPECT_LT(d["samples"][0]["reconstruction"]["chamfer_l1"].get<double>(), 1e-4);
    EXPECT_DOUBLE_EQ(d["samples"][0]["reconstruction"]["f_score"].get<double>(), 1.0);
    EXPECT_GT(d["samples"][1]["reconstruction"]["chamfer_l1"].get<double>(), 0.01);
    EXPECT_TRUE(d["metrics"].contains("1dof"));
    // by aspect ratio: a group per W/H (the two scenes have 3:4 and 2:3 images)
    char a0[32], a1[32];
    std::snprintf(a0, sizeof(a0), "%.2f", static_cast<double>(truth_[0].width) / static_cast<double>(truth_[0].height));
    std::snprintf(a1, sizeof(a1), "%.2f", static_cast<double>(truth_[1].width) / static_cast<double>(truth_[1].height));
    ASSERT_STRNE(a0, a1);
    ASSERT_TRUE(d["metrics"].contains("by_aspect"));
    EXPECT_EQ(d["metrics"]["by_aspect"].size(), 2u);
    EXPECT_EQ(d["metrics"]["by_aspect"][a0]["images"], 1);
    EXPECT_NEAR(d["metrics"]["by_aspect"][a0]["4dof"]["e_f_mean"].get<double>(), 0.0, 1e-5);
    EXPECT_NEAR(d["metrics"]["by_aspect"][a1]["4dof"]["e_f_mean"].get<double>(), 0.1, 1e-5);
  }
  std::vector<calib::Intrinsics> truth_;
};

TEST_F(EvalCli, FolderDatasetKnownAnswers) { expect_known_answers(run_eval((dir_ / "data").string(), (dir_ / "pred").string())); }

TEST_F(EvalCli, Hdf5DatasetKnownAnswers) { expect_known_answers(run_eval((dir_ / "set.h5").string(), (dir_ / "pred_h5").string())); }

TEST_F(EvalCli, BadDatasetsEndWithOneLine) {
  auto refused = [&](const std::string& args, const std::string& want) {
    const CliRun r = run_command(std::string(DIFFCALIB_BINARY) + " eval " + args + " --quiet --out " + (dir_ / "bad").string());
    EXPECT_NE(r.code, 0) << args;
    EXPECT_NE(r.err.find(want), std::string::npos) << r.err;
    EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << r.err;
    EXPECT_FALSE(fs::exists(dir_ / "bad" / "eval.json"));
  };
  refused((dir_ / "missing").string() + " --predictions " + (dir_ / "pred").string(), "no such file");
  fs::create_directories(dir_ / "empty");
  refused((dir_ / "empty").string() + " --predictions " + (dir_ / "pred").string(), "no images with cameras");
  std::ofstream(dir_ / "data" / "cameras.json") << R"({"000000.png": {"fx": 1, "fy": 1, "cx": 0}})";
  refused((dir_ / "data").string() + " --predictions " + (dir_ / "pred").string(), "missing number 'cy'");
  std::ofstream(dir_ / "data" / "cameras.json") << "{not json";
  refused((dir_ / "data").string() + " --predictions " + (dir_ / "pred").string(), "not a JSON object");
  refused((dir_ / "set.h5").string() + " --predictions " + (dir_ / "nowhere").string(), "no such folder");
}

}  // namespace

// The fuzzer's findings and seeds (tests/fuzz/corpus/hdf5): every file is listed and
// read, and each problem ends as an Error, never a crash (a compact dataset without
// its data once crashed libhdf5's read; a malformed object header leaks inside it).
TEST(MonoCalibHdf5, TheFuzzCorpusEndsInErrorsOrSamples) {
  const std::filesystem::path corpus = std::filesystem::path(DIFFCALIB_SOURCE_DIR) / "tests/fuzz/corpus/hdf5";
  int files = 0, refused = 0;
  for (const auto& entry : std::filesystem::directory_iterator(corpus)) {
    ++files;
    try {
      for (const std::string& group : eval::list_monocalib_samples(entry.path().string())) {
        try {
          (void)eval::read_monocalib_sample(entry.path().string(), group);
        } catch (const Error&) {
          ++refused;
        }
      }
    } catch (const Error&) {
      ++refused;
    }
  }
  EXPECT_GE(files, 4);
  EXPECT_GE(refused, 2) << "the two malformed files";
}
