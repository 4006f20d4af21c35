#include "calib/outputs.h"

#include <signal.h>
#include <unistd.h>

#include <cerrno>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "engine/error.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"
#include "calib/pointcloud.h"

namespace diffcalib::calib {

namespace fs = std::filesystem;

std::string colmap_cameras(const Intrinsics& k) {
  std::ostringstream s;
  s.precision(10);
  s << "# Camera list with one line of data per camera:\n"
    << "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
    << "# Number of cameras: 1\n"
    << "1 PINHOLE " << k.width << " " << k.height << " " << k.fx << " " << k.fy << " " << k.cx << " " << k.cy << "\n";
  return s.str();
}

namespace {

void write_text(const fs::path& p, const std::string& text) {
  std::ofstream f(p, std::ios::binary | std::ios::trunc);
  f << text;
  check(static_cast<bool>(f), p.string(), ": write failed");
}

// A perceptual colour ramp (dark blue -> cyan -> yellow -> dark red) for depth previews.
void colour(float t, float* rgb) {
  static const float stops[5][3] = {{0.19f, 0.07f, 0.23f}, {0.12f, 0.56f, 0.95f}, {0.47f, 0.98f, 0.42f},
                                    {0.98f, 0.73f, 0.21f}, {0.48f, 0.02f, 0.01f}};
  t = std::clamp(t, 0.0f, 1.0f) * 4.0f;
  int i = std::min(static_cast<int>(t), 3);
  float f = t - static_cast<float>(i);
  for (int c = 0; c < 3; ++c) rgb[c] = stops[i][c] * (1 - f) + stops[i + 1][c] * f;
}

// This machine's name as staging folders carry it (no '/' or '-'), read once.
const std::string& host_name() {
  static const std::string host = [] {
    char name[256] = {};
    if (::gethostname(name, sizeof name - 1) != 0) return std::string("host");
    std::string s = name;
    for (char& c : s)
      if (c == '/' || c == '-') c = '_';
    return s;
  }();
  return host;
}

constexpr const char* kStagePrefix = ".diffcalib-partial-";

// Staging folders of this host's processes that are gone (killed mid-write) are removed;
// other hosts' (a shared filesystem) and live processes' are left alone.
void remove_dead_stages(const fs::path& dir, const std::string& host) {
  std::error_code ec;
  const std::string mine = kStagePrefix + host + "-";
  for (const fs::directory_entry& e : fs::directory_iterator(dir, ec)) {
    const std::string name = e.path().filename().string();
    if (name.rfind(mine, 0) != 0) continue;
    const long pid = std::strtol(name.c_str() + mine.size(), nullptr, 10);
    if (pid > 0 && ::kill(static_cast<pid_t>(pid), 0) != 0 && errno == ESRCH) fs::remove_all(e.path(), ec);
  }
}

}  // namespace

void remove_abandoned_stages(const std::string& dir) { remove_dead_stages(dir, host_name()); }

nlohmann::json write_outputs(const std::string& dir, const CalibrationResult& r) {
  fs::create_directories(dir);
  // staged under a name of this host, process and call: threads, and processes on
  // other machines, may write into one folder
  static std::atomic<uint64_t> calls{0};
  const std::string& host = host_name();
  remove_dead_stages(dir, host);
  const fs::path stage = fs::path(dir) / (kStagePrefix + host + "-" + std::to_string(::getpid()) + "-" +
                                          std::to_string(calls++));
  fs::remove_all(stage);
  fs::create_directories(stage);
  try {
    const int64_t H = r.incident.shape[0], W = r.incident.shape[1];
    io::write_npy((stage / "incident.npy").string(), r.incident);
    io::write_npy((stage / "depth.npy").string(), r.depth);
    io::write_image((stage / "incident.exr").string(), r.incident);
    io::write_image((stage / "depth.exr").string(), HostTensor({H, W, 1}, r.depth.data));
    HostTensor preview({H, W, 3});
    for (size_t i = 0; i < preview.data.size(); ++i) preview.data[i] = (r.incident.data[i] + 1.0f) / 2.0f;
    io::write_image((stage / "incident.png").string(), preview);
    auto [lo, hi] = std::minmax_element(r.depth.data.begin(), r.depth.data.end());
    const float range = std::max(*hi - *lo, 1e-6f);
    for (int64_t p = 0; p < H * W; ++p) colour((r.depth.data[p] - *lo) / range, &preview.data[p * 3]);
    io::write_image((stage / "depth.png").string(), preview);
    write_text(stage / "cameras.txt", colmap_cameras(r.k));
    PointCloud pc = make_point_cloud(r.points_depth.data.empty() ? r.depth : r.points_depth, r.colour, r.processing_k);
    write_ply((stage / "points.ply").string(), pc);
    write_glb((stage / "scene.glb").string(), pc, r.processing_k, r.k);
    static const char* const kFiles[] = {"incident.npy", "depth.npy",  "incident.exr", "depth.exr", "incident.png",
                                         "depth.png",    "cameras.txt", "points.ply",   "scene.glb"};
    // the files' sizes, which --resume checks a result against (collection.h)
    nlohmann::json intrinsics = r.intrinsics;
    for (const char* name : kFiles) intrinsics["files"][name] = fs::file_size(stage / name);
    write_text(stage / "intrinsics.json", intrinsics.dump(2) + "\n");
    // an earlier result's intrinsics.json goes first, so that the folder never pairs
    // it with this result's files; then the files, intrinsics.json last
    fs::remove(fs::path(dir) / "intrinsics.json");
    for (const char* name : kFiles) fs::rename(stage / name, fs::path(dir) / name);
    fs::rename(stage / "intrinsics.json", fs::path(dir) / "intrinsics.json");
    fs::remove_all(stage);
    return intrinsics;
  } catch (...) {
    std::error_code ec;
    fs::remove_all(stage, ec);
    throw;
  }
}

}  // namespace diffcalib::calib
