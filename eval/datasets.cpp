#include "eval/datasets.h"

#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <fstream>

#include "engine/error.h"
#include "engine/io/npy.h"
#include "eval/hdf5.h"

namespace diffcalib::eval {

namespace fs = std::filesystem;
using nlohmann::json;

bool is_image_file(const fs::path& p) {
  std::string ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  for (const char* e : {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr", ".bmp", ".ppm", ".pnm", ".webp"})
    if (ext == e) return true;
  return false;
}

bool is_hdf5_file(const fs::path& p) {
  const std::string ext = p.extension().string();
  return ext == ".h5" || ext == ".hdf5" || ext == ".hdf";
}

namespace {

double number(const json& j, const char* key, const std::string& where) {
  check(j.contains(key) && j[key].is_number(), where, ": missing number '", key, "'");
  const double v = j[key].get<double>();
  check(std::isfinite(v), where, ": '", key, "' is not finite");
  return v;
}

}  // namespace

calib::Intrinsics camera_from_json(const json& j, const std::string& where) {
  check(j.is_object(), where, ": a camera must be a JSON object");
  calib::Intrinsics k;
  if (j.contains("K")) {
    const json& m = j["K"];
    check(m.is_array() && m.size() == 3, where, ": 'K' must be a 3x3 array");
    auto at = [&](size_t r, size_t c) {
      check(m[r].is_array() && m[r].size() == 3 && m[r][c].is_number(), where, ": 'K' must be a 3x3 array of numbers");
      return m[r][c].get<double>();
    };
    k.fx = at(0, 0), k.fy = at(1, 1), k.cx = at(0, 2), k.cy = at(1, 2);
  } else {
    k.fx = number(j, "fx", where), k.fy = number(j, "fy", where), k.cx = number(j, "cx", where), k.cy = number(j, "cy", where);
  }
  check(k.fx > 0 && k.fy > 0, where, ": focal lengths must be positive");
  if (j.contains("width")) k.width = static_cast<int64_t>(number(j, "width", where));
  if (j.contains("height")) k.height = static_cast<int64_t>(number(j, "height", where));
  return k;
}

HostTensor read_depth_file(const std::string& path) {
  HostTensor d = fs::path(path).extension() == ".npy" ? io::read_npy(path) : io::read_image_data(path);
  if (d.shape.size() == 3 && d.shape[2] == 1) d.shape.pop_back();
  check(d.shape.size() == 2, path, ": depth must be [H, W], not ", d.shape);
  return d;
}

namespace {

void attach_truth(EvalSample& s, calib::Intrinsics k, const std::string& where) {
  check(k.width == 0 || (k.width == s.image.width && k.height == s.image.height), where, ": the camera is for ", k.width,
        "x", k.height, " but the image is ", s.image.width, "x", s.image.height);
  k.width = s.image.width;
  k.height = s.image.height;
  s.truth = k;
  if (!s.depth.data.empty())
    check(s.depth.shape[0] == s.image.height && s.depth.shape[1] == s.image.width, where, ": depth is ", s.depth.shape,
          " but the image is ", s.image.width, "x", s.image.height);
}

class FolderDataset : public DatasetReader {
 public:
  explicit FolderDataset(const fs::path& dir) : dir_(dir) {
    const fs::path cameras = dir / "cameras.json";
    if (fs::exists(cameras)) {
      std::ifstream f(cameras);
      json j = json::parse(f, nullptr, false);
      check(!j.is_discarded() && j.is_object(), cameras.string(), ": not a JSON object of cameras");
      for (auto& [file, cam] : j.items()) {
        check(file.find("..") == std::string::npos && !fs::path(file).is_absolute(), cameras.string(), ": '", file,
              "' must be a file inside the folder");
        entries_.push_back({file, cam});
      }
    } else {
      for (const auto& e : fs::directory_iterator(dir)) {
        if (!e.is_regular_file() || !is_image_file(e.path())) continue;
        fs::path meta = e.path();
        meta.replace_extension(".json");
        check(fs::exists(meta), e.path().string(), ": no ", meta.filename().string(), " and no cameras.json in ",
              dir.string());
        std::ifstream f(meta);
        json cam = json::parse(f, nullptr, false);
        check(!cam.is_discarded(), meta.string(), ": not valid JSON");
        entries_.push_back({e.path().filename().string(), cam});
      }
    }
    std::sort(entries_.begin(), entries_.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
    check(!entries_.empty(), dir.string(), ": no images with cameras");
  }
  std::string name() const override { return dir_.filename().empty() ? dir_.parent_path().filename().string() : dir_.filename().string(); }
  size_t size() const override { return entries_.size(); }
  EvalSample load(size_t i, uint64_t max_pixels) const override {
    const auto& [file, cam] = entries_[i];
    const std::string where = (dir_ / file).string();
    EvalSample s;
    s.name = fs::path(file).stem().string();
    s.image = io::load_image(where, max_pixels);
    if (cam.contains("depth")) {
      check(cam["depth"].is_string(), where, ": 'depth' must name a file");
      s.depth = read_depth_file((dir_ / cam["depth"].get<std::string>()).string());
    }
    attach_truth(s, camera_from_json(cam, where), where);
    return s;
  }

 private:
  fs::path dir_;
  std::vector<std::pair<std::string, json>> entries_;
};

// Encoded image bytes to a temporary file the image loader can open (it picks the
// decoder by extension), removed again when the sample is loaded.
std::string extension_for(const std::vector<uint8_t>& b) {
  if (b.size() >= 3 && b[0] == 0xFF && b[1] == 0xD8 && b[2] == 0xFF) return ".jpg";
  if (b.size() >= 8 && b[0] == 0x89 && b[1] == 'P' && b[2] == 'N' && b[3] == 'G') return ".png";
  if (b.size() >= 4 && ((b[0] == 'I' && b[1] == 'I') || (b[0] == 'M' && b[1] == 'M'))) return ".tif";
  if (b.size() >= 2 && b[0] == 'B' && b[1] == 'M') return ".bmp";
  return ".img";
}

class Hdf5Dataset : public DatasetReader {
 public:
  explicit Hdf5Dataset(const fs::path& path) : path_(path) {
    std::vector<fs::path> files;
    if (fs::is_directory(path)) {
      for (const auto& e : fs::directory_iterator(path))
        if (e.is_regular_file() && is_hdf5_file(e.path())) files.push_back(e.path());
      std::sort(files.begin(), files.end());
    } else {
      files.push_back(path);
    }
    for (const auto& f : files)
      for (const auto& g : list_monocalib_samples(f.string())) samples_.push_back({f.string(), g});
    check(!samples_.empty(), path.string(), ": no samples (groups with 'color' and 'intrinsic')");
  }
  std::string name() const override { return fs::is_directory(path_) ? path_.filename().string() : path_.stem().string(); }
  size_t size() const override { return samples_.size(); }
  EvalSample load(size_t i, uint64_t max_pixels) const override {
    const auto& [file, group] = samples_[i];
    const std::string where = file + ":" + group;
    MonoCalibSample m = read_monocalib_sample(file, group);
    const fs::path tmp = fs::temp_directory_path() /
                         ("diffcalib-eval-" + std::to_string(::getpid()) + "-" + std::to_string(i) + extension_for(m.color));
    {
      std::ofstream f(tmp, std::ios::binary);
      f.write(reinterpret_cast<const char*>(m.color.data()), static_cast<std::streamsize>(m.color.size()));
      check(static_cast<bool>(f), "cannot write the temporary file ", tmp.string());
    }
    EvalSample s;
    std::string stem = fs::path(file).stem().string() + (group == "/" ? "" : group);
    std::replace(stem.begin(), stem.end(), '/', '_');
    s.name = stem;
    try {
      s.image = io::load_image(tmp.string(), max_pixels);
    } catch (const std::exception& e) {
      fs::remove(tmp);
      fail(where, ": color: ", e.what());
    }
    fs::remove(tmp);
    s.depth = std::move(m.depth);
    calib::Intrinsics k;
    k.fx = m.K[0], k.fy = m.K[4], k.cx = m.K[2], k.cy = m.K[5];
    attach_truth(s, k, where);
    return s;
  }

 private:
  fs::path path_;
  std::vector<std::pair<std::string, std::string>> samples_;
};

}  // namespace

std::unique_ptr<DatasetReader> open_dataset(const std::string& path) {
  const fs::path p(path);
  check(fs::exists(p), path, ": no such file or folder");
  if (fs::is_regular_file(p)) {
    check(is_hdf5_file(p), path, ": a dataset is a folder or a .h5/.hdf5 file");
    return std::make_unique<Hdf5Dataset>(p);
  }
  if (!fs::exists(p / "cameras.json")) {
    for (const auto& e : fs::directory_iterator(p))
      if (e.is_regular_file() && is_hdf5_file(e.path())) return std::make_unique<Hdf5Dataset>(p);
  }
  return std::make_unique<FolderDataset>(p);
}


Prediction read_prediction(const std::string& dir, const std::string& name) {
  const fs::path base = fs::path(dir) / name;
  Prediction p;
  p.incident = io::read_npy((base / "incident.npy").string());
  check(p.incident.shape.size() == 3 && p.incident.shape[2] == 3, (base / "incident.npy").string(),
        ": an incident map is [H, W, 3], not ", p.incident.shape);
  if (fs::exists(base / "depth.npy")) p.depth = read_depth_file((base / "depth.npy").string());
  return p;
}

std::vector<float> resize_map(const HostTensor& m, int64_t W, int64_t H) {
  const int64_t h = m.shape[0], w = m.shape[1];
  std::vector<float> out(static_cast<size_t>(W * H));
  for (int64_t j = 0; j < H; ++j) {
    const double y = std::clamp((j + 0.5) * h / H - 0.5, 0.0, static_cast<double>(h - 1));
    const int64_t y0 = static_cast<int64_t>(y), y1 = std::min(h - 1, y0 + 1);
    const double ty = y - y0;
    for (int64_t i = 0; i < W; ++i) {
      const double x = std::clamp((i + 0.5) * w / W - 0.5, 0.0, static_cast<double>(w - 1));
      const int64_t x0 = static_cast<int64_t>(x), x1 = std::min(w - 1, x0 + 1);
      const double tx = x - x0;
      const double top = m[y0 * w + x0] * (1 - tx) + m[y0 * w + x1] * tx;
      const double bottom = m[y1 * w + x0] * (1 - tx) + m[y1 * w + x1] * tx;
      out[static_cast<size_t>(j * W + i)] = static_cast<float>(top * (1 - ty) + bottom * ty);
    }
  }
  return out;
}

}  // namespace diffcalib::eval
