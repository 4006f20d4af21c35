// diffcalib-synth: writes a dataset of procedural scenes with exact cameras, in
// the folder layout `diffcalib eval` and tools/train read:
//   DIR/NNNNNN.png            the image
//   DIR/NNNNNN.depth.npy      float32 [H, W] z-depth in metres
//   DIR/NNNNNN.incident.npy   float32 [H, W, 3] (with --incident)
//   DIR/cameras.json          {"NNNNNN.png": {"fx", "fy", "cx", "cy", "width", "height", "depth", "kind", "seed",
//                              "rotation" (row-major world-from-camera), "position" (metres, y up)}}
// Sample i of a run with --seed S is drawn from seed S * 1000003 + i, so a run
// can be split over several processes with --first.
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <atomic>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <thread>

#include "engine/io/image.h"
#include "engine/io/npy.h"
#include "synth/scene.h"

namespace fs = std::filesystem;
using namespace diffcalib;

int main(int argc, char** argv) {
  CLI::App app{"diffcalib-synth: procedural scenes with known cameras (image, depth, incident map)"};
  std::string out_dir;
  int64_t count = 100, first = 0;
  uint64_t seed = 1;
  synth::SampleOptions options;
  std::string kinds = "room,street";
  bool write_incident = false;
  unsigned threads = std::max(1u, std::thread::hardware_concurrency());
  app.add_option("--out", out_dir, "output folder")->required();
  app.add_option("--count", count, "number of samples")->check(CLI::Range(int64_t{1}, int64_t{10'000'000}));
  app.add_option("--first", first, "index of the first sample")->check(CLI::NonNegativeNumber);
  app.add_option("--seed", seed, "dataset seed (train and test sets use different ones)");
  app.add_option("--long-side", options.long_side, "image size along the longer side")->check(CLI::Range(16, 4096));
  app.add_option("--supersample", options.samples_per_axis, "n x n colour samples per pixel")->check(CLI::Range(1, 8));
  app.add_option("--kinds", kinds, "scene kinds: room, street or room,street");
  app.add_flag("--incident", write_incident, "also write NNNNNN.incident.npy");
  app.add_option("--threads", threads, "worker threads")->check(CLI::Range(1u, 256u));
  CLI11_PARSE(app, argc, argv);

  options.room = kinds.find("room") != std::string::npos;
  options.street = kinds.find("street") != std::string::npos;
  if (!options.room && !options.street) {
    std::fprintf(stderr, "error: --kinds must name room, street or both\n");
    return 2;
  }
  try {
    fs::create_directories(out_dir);
    nlohmann::json cameras = nlohmann::json::object();
    std::mutex mutex;
    std::atomic<int64_t> next{0};
    std::atomic<bool> failed{false};
    std::string failure;
    auto worker = [&] {
      for (int64_t k = next++; k < count && !failed; k = next++) {
        try {
          const int64_t index = first + k;
          const uint64_t sample_seed = seed * 1000003ull + static_cast<uint64_t>(index);
          const synth::Sample s = synth::render_sample(sample_seed, options);
          char stem[32];
          std::snprintf(stem, sizeof(stem), "%06lld", static_cast<long long>(index));
          const int64_t h = s.camera.height, w = s.camera.width;
          io::write_image((fs::path(out_dir) / (std::string(stem) + ".png")).string(), HostTensor({h, w, 3}, s.rgb));
          io::write_npy((fs::path(out_dir) / (std::string(stem) + ".depth.npy")).string(), HostTensor({h, w}, s.depth));
          if (write_incident)
            io::write_npy((fs::path(out_dir) / (std::string(stem) + ".incident.npy")).string(), HostTensor({h, w, 3}, s.incident));
          nlohmann::json entry = {{"fx", s.camera.fx}, {"fy", s.camera.fy}, {"cx", s.camera.cx}, {"cy", s.camera.cy},
                                  {"width", w}, {"height", h}, {"depth", std::string(stem) + ".depth.npy"},
                                  {"kind", synth::scene_kind_name(s.kind)}, {"seed", sample_seed},
                                  {"rotation", s.rotation}, {"position", s.position}};
          std::lock_guard lock(mutex);
          cameras[std::string(stem) + ".png"] = entry;
        } catch (const std::exception& e) {
          std::lock_guard lock(mutex);
          if (!failed.exchange(true)) failure = e.what();
        }
      }
    };
    std::vector<std::thread> pool;
    for (unsigned t = 0; t < threads; ++t) pool.emplace_back(worker);
    for (auto& t : pool) t.join();
    if (failed) throw std::runtime_error(failure);
    // cameras.json last, atomically: its presence means the folder is complete.
    const fs::path final_path = fs::path(out_dir) / "cameras.json", temp_path = fs::path(out_dir) / ".cameras.json.tmp";
    {
      std::ofstream file(temp_path);
      file << cameras.dump(1) << "\n";
      if (!file) throw std::runtime_error("cannot write " + temp_path.string());
    }
    fs::rename(temp_path, final_path);
    std::fprintf(stderr, "diffcalib-synth: wrote %lld samples to %s\n", static_cast<long long>(count), out_dir.c_str());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
  return 0;
}
