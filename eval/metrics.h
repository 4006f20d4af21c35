// Accuracy metrics of `diffcalib eval`.
//   Calibration (WildCamera protocol, docs/reference.md "Metrics"):
//     e_f = max(|fx' - fx| / fx, |fy' - fy| / fy)
//     e_b = max(2 |cx' - cx| / W, 2 |cy' - cy| / H)
//   Reconstruction (the paper's comparison with LeReS): the predicted depth is
//   aligned to the ground truth by least-squares scale and shift, both depths are
//   back-projected with their own intrinsics (identity pose), and the clouds are
//   compared by Chamfer L1 distance (mean nearest-neighbour distance, averaged over
//   both directions) and F-score at a distance threshold.
#pragma once
#include <Eigen/Core>
#include <cstdint>
#include <vector>

#include "calib/intrinsics.h"

namespace diffcalib::eval {

using calib::Intrinsics;

double focal_error(const Intrinsics& estimate, const Intrinsics& truth);
double principal_point_error(const Intrinsics& estimate, const Intrinsics& truth);

struct AffineFit {
  double scale = 1, shift = 0;
  int64_t pixels = 0;
};
// Least squares scale * predicted + shift = truth over the pixels where valid != 0.
AffineFit fit_scale_shift(const std::vector<float>& predicted, const std::vector<float>& truth,
                          const std::vector<uint8_t>& valid);

// Camera-frame points X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z of the valid
// pixels of a [H, W] z-depth map (k at the map's size), taking every `stride`-th.
std::vector<Eigen::Vector3d> back_project(const std::vector<float>& depth, const std::vector<uint8_t>& valid,
                                          const Intrinsics& k, int64_t stride = 1);

struct CloudScore {
  double chamfer_l1 = 0;  // same units as the depth
  double precision = 0, recall = 0, f_score = 0;  // at the threshold
};
CloudScore compare_clouds(const std::vector<Eigen::Vector3d>& predicted, const std::vector<Eigen::Vector3d>& truth,
                          double threshold);

// Nearest neighbours in 3D (a k-d tree over a fixed point set).
class PointIndex {
 public:
  explicit PointIndex(std::vector<Eigen::Vector3d> points);
  // Distance from q to the nearest indexed point (infinity when the set is empty).
  double nearest_distance(const Eigen::Vector3d& q) const;

 private:
  struct Node {
    int32_t point = -1, left = -1, right = -1;
    int8_t axis = 0;
  };
  int32_t build(std::vector<int32_t>& ids, size_t begin, size_t end, int depth);
  void search(int32_t node, const Eigen::Vector3d& q, double& best2) const;
  std::vector<Eigen::Vector3d> points_;
  std::vector<Node> nodes_;
  int32_t root_ = -1;
};

}  // namespace diffcalib::eval
