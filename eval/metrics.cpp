#include "eval/metrics.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "engine/error.h"

namespace diffcalib::eval {

double focal_error(const Intrinsics& e, const Intrinsics& t) {
  return std::max(std::abs(e.fx - t.fx) / t.fx, std::abs(e.fy - t.fy) / t.fy);
}

double principal_point_error(const Intrinsics& e, const Intrinsics& t) {
  return std::max(2.0 * std::abs(e.cx - t.cx) / static_cast<double>(t.width),
                  2.0 * std::abs(e.cy - t.cy) / static_cast<double>(t.height));
}

AffineFit fit_scale_shift(const std::vector<float>& p, const std::vector<float>& t, const std::vector<uint8_t>& valid) {
  check(p.size() == t.size() && t.size() == valid.size(), "fit_scale_shift: sizes differ");
  double n = 0, sp = 0, st = 0, spp = 0, spt = 0;
  for (size_t i = 0; i < p.size(); ++i) {
    if (!valid[i]) continue;
    n += 1, sp += p[i], st += t[i], spp += double(p[i]) * p[i], spt += double(p[i]) * t[i];
  }
  AffineFit fit;
  fit.pixels = static_cast<int64_t>(n);
  if (n < 2) return fit;
  const double var = spp - sp * sp / n;
  if (var <= 1e-12 * std::max(1.0, spp)) {  // constant prediction: only a shift can be fitted
    fit.scale = 0;
    fit.shift = st / n;
    return fit;
  }
  fit.scale = (spt - sp * st / n) / var;
  fit.shift = (st - fit.scale * sp) / n;
  return fit;
}

std::vector<Eigen::Vector3d> back_project(const std::vector<float>& depth, const std::vector<uint8_t>& valid,
                                          const Intrinsics& k, int64_t stride) {
  check(static_cast<int64_t>(depth.size()) == k.width * k.height && valid.size() == depth.size(),
        "back_project: depth is not ", k.width, "x", k.height);
  std::vector<Eigen::Vector3d> points;
  int64_t count = 0;
  for (int64_t j = 0; j < k.height; ++j)
    for (int64_t i = 0; i < k.width; ++i) {
      const size_t p = static_cast<size_t>(j * k.width + i);
      if (!valid[p]) continue;
      if (count++ % stride != 0) continue;
      const double z = depth[p];
      points.emplace_back((i + 0.5 - k.cx) * z / k.fx, (j + 0.5 - k.cy) * z / k.fy, z);
    }
  return points;
}

PointIndex::PointIndex(std::vector<Eigen::Vector3d> points) : points_(std::move(points)) {
  std::vector<int32_t> ids(points_.size());
  for (size_t i = 0; i < ids.size(); ++i) ids[i] = static_cast<int32_t>(i);
  nodes_.reserve(points_.size());
  root_ = build(ids, 0, ids.size(), 0);
}

int32_t PointIndex::build(std::vector<int32_t>& ids, size_t begin, size_t end, int depth) {
  if (begin >= end) return -1;
  const int axis = depth % 3;
  const size_t mid = begin + (end - begin) / 2;
  std::nth_element(ids.begin() + static_cast<std::ptrdiff_t>(begin), ids.begin() + static_cast<std::ptrdiff_t>(mid),
                   ids.begin() + static_cast<std::ptrdiff_t>(end),
                   [&](int32_t a, int32_t b) { return points_[a][axis] < points_[b][axis]; });
  const int32_t node = static_cast<int32_t>(nodes_.size());
  nodes_.push_back({ids[mid], -1, -1, static_cast<int8_t>(axis)});
  const int32_t left = build(ids, begin, mid, depth + 1);
  const int32_t right = build(ids, mid + 1, end, depth + 1);
  nodes_[node].left = left;
  nodes_[node].right = right;
  return node;
}

void PointIndex::search(int32_t node, const Eigen::Vector3d& q, double& best2) const {
  while (node >= 0) {
    const Node& n = nodes_[node];
    const Eigen::Vector3d& p = points_[n.point];
    best2 = std::min(best2, (p - q).squaredNorm());
    const double delta = q[n.axis] - p[n.axis];
    const int32_t near = delta < 0 ? n.left : n.right, far = delta < 0 ? n.right : n.left;
    if (far >= 0 && delta * delta < best2) search(far, q, best2);
    node = near;
  }
}

double PointIndex::nearest_distance(const Eigen::Vector3d& q) const {
  double best2 = std::numeric_limits<double>::infinity();
  search(root_, q, best2);
  return std::sqrt(best2);
}

CloudScore compare_clouds(const std::vector<Eigen::Vector3d>& predicted, const std::vector<Eigen::Vector3d>& truth,
                          double threshold) {
  check(!predicted.empty() && !truth.empty(), "compare_clouds: an empty point cloud");
  const PointIndex truth_index(truth), predicted_index(predicted);
  double to_truth = 0, to_predicted = 0;
  int64_t close_predicted = 0, close_truth = 0;
  for (const auto& p : predicted) {
    const double d = truth_index.nearest_distance(p);
    to_truth += d;
    close_predicted += d < threshold;
  }
  for (const auto& t : truth) {
    const double d = predicted_index.nearest_distance(t);
    to_predicted += d;
    close_truth += d < threshold;
  }
  CloudScore s;
  s.chamfer_l1 = 0.5 * (to_truth / static_cast<double>(predicted.size()) + to_predicted / static_cast<double>(truth.size()));
  s.precision = static_cast<double>(close_predicted) / static_cast<double>(predicted.size());
  s.recall = static_cast<double>(close_truth) / static_cast<double>(truth.size());
  s.f_score = s.precision + s.recall > 0 ? 2 * s.precision * s.recall / (s.precision + s.recall) : 0.0;
  return s;
}

}  // namespace diffcalib::eval
