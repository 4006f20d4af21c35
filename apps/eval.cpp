// `diffcalib eval DATASET...`: calibration accuracy (e_f, e_b; 4-DoF and 1-DoF
// solvers) and, where the dataset has ground-truth depth, reconstruction accuracy
// (Chamfer L1, F-score) over datasets given as
//   - a folder of images with cameras.json ({"name.png": {"fx","fy","cx","cy"[,"depth"]}})
//     or one NAME.json per image (the same keys, or "K": 3x3);
//   - MonoCalib / WildCamera HDF5 files (a file, or a folder of .h5/.hdf5 files).
// Writes OUT/eval.json and OUT/report.html (inline SVG plots) and prints a table.
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <nlohmann/json.hpp>
#include <numeric>
#include <optional>
#include <sstream>
#include <tuple>

#include "apps/commands.h"
#include "apps/stats.h"
#include "apps/options.h"
#include "calib/calibrator.h"
#include "calib/metrics.h"
#include "calib/solver.h"
#include "engine/error.h"
#include "engine/io/hdf5.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"

namespace diffcalib::app {

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

struct EvalOptions {
  std::vector<std::string> datasets;
  std::string model, out = "diffcalib-eval", predictions, baseline_from, processing_res, precision = "fp32", device;
  int steps = 10, ensemble = 10, limit = 0, cloud_points = 20000;
  uint64_t seed = 42;
  double max_pixels = 100e6, f_threshold = 0.05, max_depth = 0;
  bool quiet = false;
};

// ------------------------------------------------------------------ datasets

struct EvalSample {
  std::string name;   // unique within its dataset; also the predictions sub-folder
  io::LoadedImage image;
  calib::Intrinsics truth;
  HostTensor depth;   // [H, W] ground truth, empty when none
};

class DatasetReader {
 public:
  virtual ~DatasetReader() = default;
  virtual std::string name() const = 0;
  virtual size_t size() const = 0;
  virtual EvalSample load(size_t i, uint64_t max_pixels) const = 0;
};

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

double number(const json& j, const char* key, const std::string& where) {
  check(j.contains(key) && j[key].is_number(), where, ": missing number '", key, "'");
  const double v = j[key].get<double>();
  check(std::isfinite(v), where, ": '", key, "' is not finite");
  return v;
}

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

// Ground-truth depth files: .npy ([H, W] or [H, W, 1]) or a single-channel image (EXR).
HostTensor read_depth_file(const std::string& path) {
  HostTensor d = fs::path(path).extension() == ".npy" ? io::read_npy(path) : io::read_image_data(path);
  if (d.shape.size() == 3 && d.shape[2] == 1) d.shape.pop_back();
  check(d.shape.size() == 2, path, ": depth must be [H, W], not ", d.shape);
  return d;
}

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
      for (const auto& g : io::list_monocalib_samples(f.string())) samples_.push_back({f.string(), g});
    check(!samples_.empty(), path.string(), ": no samples (groups with 'color' and 'intrinsic')");
  }
  std::string name() const override { return fs::is_directory(path_) ? path_.filename().string() : path_.stem().string(); }
  size_t size() const override { return samples_.size(); }
  EvalSample load(size_t i, uint64_t max_pixels) const override {
    const auto& [file, group] = samples_[i];
    const std::string where = file + ":" + group;
    io::MonoCalibSample m = io::read_monocalib_sample(file, group);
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

// ------------------------------------------------------------------ predictions

struct Prediction {
  HostTensor incident;  // [h, w, 3] at the processing size
  HostTensor depth;     // [h, w], empty when none
};

Prediction read_prediction(const std::string& dir, const std::string& name) {
  const fs::path base = fs::path(dir) / name;
  Prediction p;
  p.incident = io::read_npy((base / "incident.npy").string());
  check(p.incident.shape.size() == 3 && p.incident.shape[2] == 3, (base / "incident.npy").string(),
        ": an incident map is [H, W, 3], not ", p.incident.shape);
  if (fs::exists(base / "depth.npy")) p.depth = read_depth_file((base / "depth.npy").string());
  return p;
}

// Bilinear resize of a [h, w] map to [H, W] (pixel centres aligned, edges clamped).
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

// ------------------------------------------------------------------ scoring

struct SolverScore {
  calib::Intrinsics k;
  double e_f = 0, e_b = 0;
};

struct SampleResult {
  std::string name;
  calib::Intrinsics truth;
  std::map<std::string, SolverScore> solvers;  // "4dof", "1dof", "baseline"
  std::optional<calib::CloudScore> cloud;
};

SolverScore score(const calib::Intrinsics& k, const calib::Intrinsics& truth) {
  return {k, calib::focal_error(k, truth), calib::principal_point_error(k, truth)};
}

std::optional<calib::CloudScore> score_reconstruction(const EvalOptions& o, const EvalSample& s, const HostTensor& predicted,
                                                      const calib::Intrinsics& k) {
  if (s.depth.data.empty() || predicted.data.empty()) return std::nullopt;
  const int64_t W = s.image.width, H = s.image.height;
  const std::vector<float> pred = resize_map(predicted, W, H);
  // ground-truth pixels with depth; of those, the ones the prediction covers
  std::vector<uint8_t> truth_valid(pred.size()), valid(pred.size());
  int64_t n_valid = 0;
  for (size_t i = 0; i < valid.size(); ++i) {
    const float d = s.depth.data[i];
    truth_valid[i] = std::isfinite(d) && d > 0 && (o.max_depth <= 0 || d <= o.max_depth);
    valid[i] = truth_valid[i] && std::isfinite(pred[i]);
    n_valid += valid[i];
  }
  if (n_valid < 16) return std::nullopt;
  const calib::AffineFit fit = calib::fit_scale_shift(pred, s.depth.data, valid);
  std::vector<float> aligned(pred.size());
  for (size_t i = 0; i < pred.size(); ++i) {
    aligned[i] = static_cast<float>(fit.scale * pred[i] + fit.shift);
    if (valid[i] && aligned[i] <= 0) valid[i] = 0;  // behind the camera after the fit: no point
  }
  const int64_t stride = std::max<int64_t>(1, n_valid / std::max(1, o.cloud_points));
  const auto predicted_cloud = calib::back_project(aligned, valid, k, stride);
  const auto truth_cloud = calib::back_project(s.depth.data, truth_valid, s.truth, stride);
  if (predicted_cloud.empty() || truth_cloud.empty()) return std::nullopt;
  return calib::compare_clouds(predicted_cloud, truth_cloud, o.f_threshold);
}

json intrinsics_json(const calib::Intrinsics& k) {
  return {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}, {"width", k.width}, {"height", k.height}};
}

struct DatasetResult {
  std::string name, path;
  std::vector<SampleResult> samples;
  std::vector<std::string> solver_names() const {
    std::vector<std::string> names;
    for (const char* n : {"4dof", "1dof", "baseline"})
      if (!samples.empty() && samples[0].solvers.count(n)) names.push_back(n);
    return names;
  }
  std::vector<double> errors(const std::string& solver, bool focal) const {
    std::vector<double> v;
    for (const auto& s : samples) v.push_back(focal ? s.solvers.at(solver).e_f : s.solvers.at(solver).e_b);
    return v;
  }
  json summary() const {
    json j = json::object();
    for (const auto& solver : solver_names()) {
      const auto ef = errors(solver, true), eb = errors(solver, false);
      j[solver] = {{"e_f_mean", mean_of(ef)}, {"e_f_median", median_of(ef)}, {"e_b_mean", mean_of(eb)}, {"e_b_median", median_of(eb)}};
    }
    std::vector<double> chamfer, fscore;
    for (const auto& s : samples)
      if (s.cloud) chamfer.push_back(s.cloud->chamfer_l1), fscore.push_back(s.cloud->f_score);
    if (!chamfer.empty())
      j["reconstruction"] = {{"images", chamfer.size()}, {"chamfer_l1_mean", mean_of(chamfer)}, {"chamfer_l1_median", median_of(chamfer)},
                             {"f_score_mean", mean_of(fscore)}, {"f_score_median", median_of(fscore)}};
    if (json a = by_aspect(); a.size() > 1) j["by_aspect"] = a;
    return j;
  }
  // Mean errors per image aspect ratio (W/H to two decimals): a squashing
  // pipeline's 4-DoF error depends on it (models/diffcalib-default/README.md).
  json by_aspect() const {
    std::map<std::string, std::vector<const SampleResult*>> groups;
    char key[32];
    for (const auto& s : samples) {
      std::snprintf(key, sizeof(key), "%.2f", static_cast<double>(s.truth.width) / static_cast<double>(s.truth.height));
      groups[key].push_back(&s);
    }
    json out = json::object();
    for (const auto& [aspect, members] : groups) {
      json g = {{"images", members.size()}};
      for (const auto& solver : solver_names()) {
        std::vector<double> ef, eb;
        for (const SampleResult* s : members) ef.push_back(s->solvers.at(solver).e_f), eb.push_back(s->solvers.at(solver).e_b);
        g[solver] = {{"e_f_mean", mean_of(ef)}, {"e_b_mean", mean_of(eb)}};
      }
      out[aspect] = g;
    }
    return out;
  }
  json to_json() const {
    json samples_json = json::array();
    for (const auto& s : samples) {
      json e = {{"name", s.name}, {"truth", intrinsics_json(s.truth)}};
      for (const auto& [solver, sc] : s.solvers) {
        json k = intrinsics_json(sc.k);
        k["e_f"] = sc.e_f;
        k["e_b"] = sc.e_b;
        e[solver] = k;
      }
      if (s.cloud)
        e["reconstruction"] = {{"chamfer_l1", s.cloud->chamfer_l1}, {"precision", s.cloud->precision},
                               {"recall", s.cloud->recall}, {"f_score", s.cloud->f_score}};
      samples_json.push_back(e);
    }
    return {{"name", name}, {"path", path}, {"images", samples.size()}, {"metrics", summary()}, {"samples", samples_json}};
  }
};

// The trivial baseline: the reference set's mean focal, as a fraction of the
// image's longer side (the field of view a camera is usually chosen by), with the
// principal point at the centre.
struct Baseline {
  double fx_over_long_side = 0, fy_over_long_side = 0;
  int64_t cameras = 0;
};

Baseline baseline_from(const std::string& cameras_json) {
  std::ifstream f(cameras_json);
  check(static_cast<bool>(f), cameras_json, ": cannot open");
  json j = json::parse(f, nullptr, false);
  check(!j.is_discarded() && j.is_object(), cameras_json, ": not a JSON object of cameras");
  Baseline b;
  for (auto& [file, cam] : j.items()) {
    const calib::Intrinsics k = camera_from_json(cam, cameras_json + ": " + file);
    check(k.width > 0 && k.height > 0, cameras_json, ": ", file, ": --baseline-from needs 'width' and 'height'");
    const double long_side = static_cast<double>(std::max(k.width, k.height));
    b.fx_over_long_side += k.fx / long_side;
    b.fy_over_long_side += k.fy / long_side;
    ++b.cameras;
  }
  check(b.cameras > 0, cameras_json, ": no cameras");
  b.fx_over_long_side /= static_cast<double>(b.cameras);
  b.fy_over_long_side /= static_cast<double>(b.cameras);
  return b;
}

// ------------------------------------------------------------------ report

std::string svg_scatter(const DatasetResult& d) {
  // estimated vs true fx (4-DoF and 1-DoF), both axes in pixels of the input image
  double lo = 1e300, hi = 0;
  for (const auto& s : d.samples) {
    lo = std::min(lo, s.truth.fx), hi = std::max(hi, s.truth.fx);
    for (const char* n : {"4dof", "1dof"})
      if (s.solvers.count(n)) lo = std::min(lo, s.solvers.at(n).k.fx), hi = std::max(hi, s.solvers.at(n).k.fx);
  }
  lo *= 0.9, hi *= 1.1;
  const double size = 320, pad = 40;
  auto px = [&](double v) { return pad + (v - lo) / (hi - lo) * size; };
  auto py = [&](double v) { return pad + size - (v - lo) / (hi - lo) * size; };
  std::ostringstream s;
  s << "<svg xmlns='http://www.w3.org/2000/svg' width='" << size + 2 * pad << "' height='" << size + 2 * pad << "'>";
  s << "<rect x='" << pad << "' y='" << pad << "' width='" << size << "' height='" << size << "' fill='none' stroke='#888'/>";
  s << "<line x1='" << px(lo) << "' y1='" << py(lo) << "' x2='" << px(hi) << "' y2='" << py(hi) << "' stroke='#bbb' stroke-dasharray='4'/>";
  const std::pair<const char*, const char*> series[] = {{"1dof", "#e08020"}, {"4dof", "#2060c0"}};
  for (const auto& [n, colour] : series)
    for (const auto& smp : d.samples)
      if (smp.solvers.count(n))
        s << "<circle cx='" << px(smp.truth.fx) << "' cy='" << py(smp.solvers.at(n).k.fx) << "' r='2.5' fill='" << colour
          << "' fill-opacity='0.7'><title>" << smp.name << ": true " << smp.truth.fx << ", " << n << " "
          << smp.solvers.at(n).k.fx << "</title></circle>";
  s << "<text x='" << pad + size / 2 << "' y='" << size + 2 * pad - 8 << "' text-anchor='middle' font-size='12'>true fx (px)</text>";
  s << "<text x='12' y='" << pad + size / 2 << "' font-size='12' transform='rotate(-90 12 " << pad + size / 2
    << ")' text-anchor='middle'>estimated fx (px)</text>";
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%.0f", lo);
  s << "<text x='" << pad << "' y='" << pad + size + 14 << "' font-size='10'>" << buf << "</text>";
  std::snprintf(buf, sizeof(buf), "%.0f", hi);
  s << "<text x='" << pad + size << "' y='" << pad + size + 14 << "' font-size='10' text-anchor='end'>" << buf << "</text>";
  s << "<text x='" << pad + 6 << "' y='" << pad + 14 << "' font-size='11' fill='#2060c0'>4-DoF</text>";
  s << "<text x='" << pad + 6 << "' y='" << pad + 28 << "' font-size='11' fill='#e08020'>1-DoF</text>";
  s << "</svg>";
  return s.str();
}

std::string svg_cdf(const DatasetResult& d, bool focal) {
  // cumulative distribution of the error, per solver, on [0, xmax]
  const double w = 360, h = 240, pad = 40;
  double xmax = 0;
  for (const auto& n : d.solver_names()) xmax = std::max(xmax, median_of(d.errors(n, focal)) * 3);
  xmax = std::max(xmax, 0.05);
  std::ostringstream s;
  s << "<svg xmlns='http://www.w3.org/2000/svg' width='" << w + 2 * pad << "' height='" << h + 2 * pad << "'>";
  s << "<rect x='" << pad << "' y='" << pad << "' width='" << w << "' height='" << h << "' fill='none' stroke='#888'/>";
  const std::map<std::string, std::string> colours{{"4dof", "#2060c0"}, {"1dof", "#e08020"}, {"baseline", "#909090"}};
  int row = 0;
  for (const auto& n : d.solver_names()) {
    std::vector<double> e = d.errors(n, focal);
    std::sort(e.begin(), e.end());
    s << "<polyline fill='none' stroke='" << colours.at(n) << "' stroke-width='1.5' points='" << pad << "," << pad + h;
    for (size_t i = 0; i < e.size(); ++i) {
      const double x = pad + std::min(e[i], xmax) / xmax * w;
      s << " " << x << "," << pad + h - static_cast<double>(i) / e.size() * h << " " << x << ","
        << pad + h - static_cast<double>(i + 1) / e.size() * h;
    }
    s << "'/>";
    s << "<text x='" << pad + w - 6 << "' y='" << pad + h - 10 - 14 * row++ << "' font-size='11' text-anchor='end' fill='"
      << colours.at(n) << "'>" << n << "</text>";
  }
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%.3f", xmax);
  s << "<text x='" << pad << "' y='" << pad + h + 14 << "' font-size='10'>0</text>";
  s << "<text x='" << pad + w << "' y='" << pad + h + 14 << "' font-size='10' text-anchor='end'>" << buf << "</text>";
  s << "<text x='" << pad + w / 2 << "' y='" << pad + h + 30 << "' font-size='12' text-anchor='middle'>"
    << (focal ? "e_f" : "e_b") << "</text>";
  s << "<text x='" << pad - 6 << "' y='" << pad + 4 << "' font-size='10' text-anchor='end'>1</text>";
  s << "<text x='" << pad - 6 << "' y='" << pad + h << "' font-size='10' text-anchor='end'>0</text>";
  s << "</svg>";
  return s.str();
}

std::string html_escape(const std::string& in) {
  std::string out;
  for (char c : in) {
    if (c == '<') out += "&lt;";
    else if (c == '>') out += "&gt;";
    else if (c == '&') out += "&amp;";
    else if (c == '\'') out += "&#39;";
    else if (c == '"') out += "&quot;";
    else out += c;
  }
  return out;
}

std::string html_report(const json& settings, const std::vector<DatasetResult>& results) {
  std::ostringstream h;
  h << "<!DOCTYPE html><html><head><meta charset='utf-8'><title>diffcalib eval</title><style>"
       "body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;margin:1em 0}"
       "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f4f4f4}"
       ".plots{display:flex;flex-wrap:wrap;gap:1em}details{margin:1em 0}</style></head><body>";
  h << "<h1>diffcalib eval</h1><p>" << html_escape(settings.dump()) << "</p>";
  char buf[256];
  for (const auto& d : results) {
    const json m = d.summary();
    h << "<h2>" << html_escape(d.name) << " (" << d.samples.size() << " images)</h2>";
    h << "<table><tr><th>solver</th><th>e_f mean</th><th>e_f median</th><th>e_b mean</th><th>e_b median</th></tr>";
    for (const auto& n : d.solver_names()) {
      std::snprintf(buf, sizeof(buf), "<tr><td>%s</td><td>%.4f</td><td>%.4f</td><td>%.4f</td><td>%.4f</td></tr>", n.c_str(),
                    m[n]["e_f_mean"].get<double>(), m[n]["e_f_median"].get<double>(), m[n]["e_b_mean"].get<double>(),
                    m[n]["e_b_median"].get<double>());
      h << buf;
    }
    h << "</table>";
    if (m.contains("by_aspect")) {
      h << "<table><tr><th>W/H</th><th>images</th>";
      for (const auto& n : d.solver_names()) h << "<th>" << n << " e_f mean</th><th>" << n << " e_b mean</th>";
      h << "</tr>";
      for (const auto& [aspect, g] : m["by_aspect"].items()) {
        h << "<tr><td>" << aspect << "</td><td>" << g["images"].get<int>() << "</td>";
        for (const auto& n : d.solver_names()) {
          std::snprintf(buf, sizeof(buf), "<td>%.4f</td><td>%.4f</td>", g[n]["e_f_mean"].get<double>(),
                        g[n]["e_b_mean"].get<double>());
          h << buf;
        }
        h << "</tr>";
      }
      h << "</table>";
    }
    if (m.contains("reconstruction")) {
      const json& r = m["reconstruction"];
      std::snprintf(buf, sizeof(buf),
                    "<p>Reconstruction (%d images): Chamfer L1 mean %.4f, median %.4f; F-score mean %.4f, median %.4f</p>",
                    r["images"].get<int>(), r["chamfer_l1_mean"].get<double>(), r["chamfer_l1_median"].get<double>(),
                    r["f_score_mean"].get<double>(), r["f_score_median"].get<double>());
      h << buf;
    }
    h << "<div class='plots'><div><h3>estimated vs true focal</h3>" << svg_scatter(d) << "</div><div><h3>e_f distribution</h3>"
      << svg_cdf(d, true) << "</div><div><h3>e_b distribution</h3>" << svg_cdf(d, false) << "</div></div>";
    h << "<details><summary>per image</summary><table><tr><th>image</th><th>true fx</th><th>true fy</th>";
    for (const auto& n : d.solver_names()) h << "<th>" << n << " fx</th><th>" << n << " e_f</th><th>" << n << " e_b</th>";
    h << "</tr>";
    for (const auto& s : d.samples) {
      std::snprintf(buf, sizeof(buf), "<td>%.1f</td><td>%.1f</td>", s.truth.fx, s.truth.fy);
      h << "<tr><td>" << html_escape(s.name) << "</td>" << buf;
      for (const auto& n : d.solver_names()) {
        const SolverScore& sc = s.solvers.at(n);
        std::snprintf(buf, sizeof(buf), "<td>%.1f</td><td>%.4f</td><td>%.4f</td>", sc.k.fx, sc.e_f, sc.e_b);
        h << buf;
      }
      h << "</tr>";
    }
    h << "</table></details>";
  }
  h << "</body></html>\n";
  return h.str();
}

void write_file_atomic(const fs::path& path, const std::string& text) {
  const fs::path tmp = path.string() + ".tmp";
  {
    std::ofstream f(tmp, std::ios::binary);
    f << text;
    check(static_cast<bool>(f), "cannot write ", tmp.string());
  }
  fs::rename(tmp, path);
}

void print_table(const std::vector<DatasetResult>& results) {
  std::printf("%-20s %7s %-9s %9s %9s %9s %9s\n", "dataset", "images", "solver", "e_f mean", "e_f med", "e_b mean", "e_b med");
  for (const auto& d : results) {
    const json m = d.summary();
    for (const auto& n : d.solver_names())
      std::printf("%-20s %7zu %-9s %9.4f %9.4f %9.4f %9.4f\n", d.name.substr(0, 20).c_str(), d.samples.size(), n.c_str(),
                  m[n]["e_f_mean"].get<double>(), m[n]["e_f_median"].get<double>(), m[n]["e_b_mean"].get<double>(),
                  m[n]["e_b_median"].get<double>());
    if (m.contains("reconstruction")) {
      const json& r = m["reconstruction"];
      std::printf("%-20s %7d %-9s chamfer L1 mean %.4f median %.4f, F-score mean %.4f median %.4f\n",
                  d.name.substr(0, 20).c_str(), r["images"].get<int>(), "points", r["chamfer_l1_mean"].get<double>(),
                  r["chamfer_l1_median"].get<double>(), r["f_score_mean"].get<double>(), r["f_score_median"].get<double>());
    }
  }
}

// ------------------------------------------------------------------ the command

void run_eval(const EvalOptions& o) {
  check(o.precision == "fp16" || o.precision == "fp32", "--precision must be fp16 or fp32");
  check(o.steps >= 1 && o.ensemble >= 1, "--steps and --ensemble must be at least 1");
  check(o.limit >= 0 && o.cloud_points >= 16, "--limit must not be negative and --cloud-points at least 16");
  check(o.f_threshold > 0, "--f-threshold must be positive");
  std::vector<std::unique_ptr<DatasetReader>> datasets;
  for (const auto& path : o.datasets) datasets.push_back(open_dataset(path));
  std::optional<Baseline> baseline;
  if (!o.baseline_from.empty()) baseline = baseline_from(o.baseline_from);
  if (!o.predictions.empty()) check(fs::is_directory(o.predictions), o.predictions, ": no such folder");

  std::unique_ptr<calib::Calibrator> cal;
  calib::CalibrateOptions co;
  std::string model;
  if (o.predictions.empty()) {
    calib::CalibratorOptions opts;
    opts.model = o.model;
    opts.precision = o.precision == "fp16" ? DType::f16 : DType::f32;
    opts.device = o.device;
    cal = std::make_unique<calib::Calibrator>(opts);
    model = cal->model();
    co.steps = o.steps;
    co.ensemble = o.ensemble;
    co.seed = o.seed;
    std::tie(co.processing_width, co.processing_height) =
        parse_size(o.processing_res, cal->pipeline().manifest().processing_res, "--processing-res");
    cal->check_options(co);  // before anything runs
  }

  std::vector<DatasetResult> results;
  for (size_t di = 0; di < datasets.size(); ++di) {
    const DatasetReader& data = *datasets[di];
    DatasetResult dr;
    dr.name = data.name();
    dr.path = o.datasets[di];
    const size_t count = o.limit > 0 ? std::min(data.size(), static_cast<size_t>(o.limit)) : data.size();
    for (size_t i = 0; i < count; ++i) {
      const EvalSample s = data.load(i, static_cast<uint64_t>(o.max_pixels));
      HostTensor incident, depth;
      if (cal) {
        calib::Inference inf = cal->infer(s.image, co);
        incident = std::move(inf.run.incident);
        depth = std::move(inf.run.depth);
      } else {
        Prediction p = read_prediction(o.predictions, s.name);
        incident = std::move(p.incident);
        depth = std::move(p.depth);
      }
      const int64_t h = incident.shape[0], w = incident.shape[1];
      calib::SolverOptions so;
      so.aspect = (static_cast<double>(h) / s.image.height) / (static_cast<double>(w) / s.image.width);
      SampleResult r;
      r.name = s.name;
      r.truth = s.truth;
      r.solvers["4dof"] = score(calib::solve_4dof(incident, so).k.rescaled(s.image.width, s.image.height), s.truth);
      r.solvers["1dof"] = score(calib::solve_1dof(incident, so).k.rescaled(s.image.width, s.image.height), s.truth);
      if (baseline) {
        calib::Intrinsics b;
        b.width = s.image.width, b.height = s.image.height;
        const double long_side = static_cast<double>(std::max(b.width, b.height));
        b.fx = baseline->fx_over_long_side * long_side;
        b.fy = baseline->fy_over_long_side * long_side;
        b.cx = 0.5 * static_cast<double>(b.width), b.cy = 0.5 * static_cast<double>(b.height);
        r.solvers["baseline"] = score(b, s.truth);
      }
      r.cloud = score_reconstruction(o, s, depth, r.solvers["4dof"].k);
      if (!o.quiet) {
        std::fprintf(stderr, "[%s %zu/%zu] %s: e_f %.4f e_b %.4f (4-DoF), e_f %.4f (1-DoF)", dr.name.c_str(), i + 1, count,
                     s.name.c_str(), r.solvers["4dof"].e_f, r.solvers["4dof"].e_b, r.solvers["1dof"].e_f);
        if (r.cloud) std::fprintf(stderr, ", chamfer %.4f F %.3f", r.cloud->chamfer_l1, r.cloud->f_score);
        std::fprintf(stderr, "\n");
      }
      dr.samples.push_back(std::move(r));
    }
    results.push_back(std::move(dr));
  }

  json settings = {{"model", model.empty() ? json(nullptr) : json(model)},
                   {"predictions", o.predictions.empty() ? json(nullptr) : json(o.predictions)},
                   {"ensemble", o.ensemble}, {"steps", o.steps}, {"seed", o.seed}, {"precision", o.precision},
                   {"f_threshold", o.f_threshold}, {"max_depth", o.max_depth}};
  if (baseline)
    settings["baseline"] = {{"from", o.baseline_from}, {"cameras", baseline->cameras},
                            {"fx_over_long_side", baseline->fx_over_long_side}, {"fy_over_long_side", baseline->fy_over_long_side}};
  json report = {{"settings", settings}, {"datasets", json::array()}};
  for (const auto& d : results) report["datasets"].push_back(d.to_json());
  fs::create_directories(o.out);
  write_file_atomic(fs::path(o.out) / "report.html", html_report(settings, results));
  write_file_atomic(fs::path(o.out) / "eval.json", report.dump(2) + "\n");
  print_table(results);
  if (!o.quiet) std::fprintf(stderr, "eval: wrote %s/eval.json and %s/report.html\n", o.out.c_str(), o.out.c_str());
}

}  // namespace

void add_eval_command(CLI::App& app) {
  auto o = std::make_shared<EvalOptions>();
  CLI::App* c = app.add_subcommand("eval", "accuracy over datasets (folders with cameras.json, MonoCalib HDF5 files)");
  c->add_option("DATASET", o->datasets, "dataset folders or .h5/.hdf5 files")->required();
  c->add_option("--model", o->model, "DiffCalib model folder (default: the shipped model)");
  c->add_option("--predictions", o->predictions,
                "score earlier `calibrate --out DIR` results (DIR/<image stem>/incident.npy, depth.npy) instead of running a model");
  c->add_option("--out", o->out, "folder for eval.json and report.html (diffcalib-eval)");
  c->add_option("--baseline-from", o->baseline_from,
                "cameras.json whose mean focal (at the image centre) is scored as a trivial baseline");
  c->add_option("--steps", o->steps, "DDIM steps (10)");
  c->add_option("--ensemble", o->ensemble, "ensemble members (10)");
  c->add_option("--seed", o->seed, "seed of the initial noise (42)");
  c->add_option("--limit", o->limit, "at most this many images per dataset");
  c->add_option("--processing-res", o->processing_res, "N or WxH (default: the model's diffcalib.json)");
  c->add_option("--precision", o->precision, "fp16 | fp32 (fp32)");
  c->add_option("--device", o->device, "Vulkan device index or name substring");
  c->add_option("--f-threshold", o->f_threshold, "F-score distance threshold, depth units (0.05)");
  c->add_option("--max-depth", o->max_depth, "ignore ground-truth depth beyond this (0: no limit)");
  c->add_option("--cloud-points", o->cloud_points, "points per cloud for Chamfer and F-score (20000)");
  c->add_option("--max-pixels", o->max_pixels, "refuse larger images before decoding (100e6)");
  c->add_flag("--quiet", o->quiet, "no progress on stderr");
  c->callback([o] { run_eval(*o); });
}

}  // namespace diffcalib::app
