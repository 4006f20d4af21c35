// Scoring for `diffcalib eval`: each image's e_f and e_b per solver and its
// reconstruction score (eval/metrics.h), summarised per dataset; and the trivial
// mean-focal baseline.
#pragma once
#include <map>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "calib/intrinsics.h"
#include "eval/datasets.h"
#include "eval/metrics.h"

namespace diffcalib::eval {

struct SolverScore {
  calib::Intrinsics k;
  double e_f = 0, e_b = 0;
};

struct SampleResult {
  std::string name;
  calib::Intrinsics truth;
  std::map<std::string, SolverScore> solvers;  // "4dof", "1dof", "baseline"
  std::optional<CloudScore> cloud;
};

SolverScore score(const calib::Intrinsics& k, const calib::Intrinsics& truth);

struct CloudOptions {
  double max_depth = 0;     // ignore ground truth beyond this (0: no limit)
  int cloud_points = 20000;  // points per cloud
  double f_threshold = 0.05;  // F-score distance, depth units
};
// The predicted depth (any size) against the sample's ground truth, back-projected
// with `k` and the true camera; nullopt without ground truth or with too few points.
std::optional<CloudScore> score_reconstruction(const CloudOptions& o, const EvalSample& s, const HostTensor& predicted,
                                               const calib::Intrinsics& k);

struct DatasetResult {
  std::string name, path;
  std::vector<SampleResult> samples;
  std::vector<std::string> solver_names() const;
  std::vector<double> errors(const std::string& solver, bool focal) const;
  nlohmann::json summary() const;
  // Mean errors per image aspect ratio (W/H to two decimals): a squashing
  // pipeline's 4-DoF error depends on it (models/diffcalib-default/README.md).
  nlohmann::json by_aspect() const;
  nlohmann::json to_json() const;
};

// The trivial baseline: the reference set's mean focal, as a fraction of the
// image's longer side (the field of view a camera is usually chosen by), with the
// principal point at the centre.
struct Baseline {
  double fx_over_long_side = 0, fy_over_long_side = 0;
  int64_t cameras = 0;
  calib::Intrinsics camera(int64_t width, int64_t height) const;  // for an image of this size
};
Baseline baseline_from(const std::string& cameras_json);

}  // namespace diffcalib::eval
