#include "eval/scoring.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>

#include "engine/error.h"
#include "engine/util/stats.h"

namespace diffcalib::eval {

using nlohmann::json;
using util::mean_of;
using util::median_of;

SolverScore score(const calib::Intrinsics& k, const calib::Intrinsics& truth) {
  return {k, focal_error(k, truth), principal_point_error(k, truth)};
}

std::optional<CloudScore> score_reconstruction(const CloudOptions& o, const EvalSample& s, const HostTensor& predicted,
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
  const AffineFit fit = fit_scale_shift(pred, s.depth.data, valid);
  std::vector<float> aligned(pred.size());
  for (size_t i = 0; i < pred.size(); ++i) {
    aligned[i] = static_cast<float>(fit.scale * pred[i] + fit.shift);
    if (valid[i] && aligned[i] <= 0) valid[i] = 0;  // behind the camera after the fit: no point
  }
  const int64_t stride = std::max<int64_t>(1, n_valid / std::max(1, o.cloud_points));
  const auto predicted_cloud = back_project(aligned, valid, k, stride);
  const auto truth_cloud = back_project(s.depth.data, truth_valid, s.truth, stride);
  if (predicted_cloud.empty() || truth_cloud.empty()) return std::nullopt;
  return compare_clouds(predicted_cloud, truth_cloud, o.f_threshold);
}

namespace {

json intrinsics_json(const calib::Intrinsics& k) {
  return {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}, {"width", k.width}, {"height", k.height}};
}

}  // namespace

std::vector<std::string> DatasetResult::solver_names() const {
  std::vector<std::string> names;
  for (const char* n : {"4dof", "1dof", "baseline"})
    if (!samples.empty() && samples[0].solvers.count(n)) names.push_back(n);
  return names;
}
std::vector<double> DatasetResult::errors(const std::string& solver, bool focal) const {
  std::vector<double> v;
  for (const auto& s : samples) v.push_back(focal ? s.solvers.at(solver).e_f : s.solvers.at(solver).e_b);
  return v;
}
json DatasetResult::summary() const {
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
json DatasetResult::by_aspect() const {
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
json DatasetResult::to_json() const {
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

calib::Intrinsics Baseline::camera(int64_t width, int64_t height) const {
  calib::Intrinsics b;
  b.width = width, b.height = height;
  const double long_side = static_cast<double>(std::max(width, height));
  b.fx = fx_over_long_side * long_side;
  b.fy = fy_over_long_side * long_side;
  b.cx = 0.5 * static_cast<double>(width), b.cy = 0.5 * static_cast<double>(height);
  return b;
}

}  // namespace diffcalib::eval
