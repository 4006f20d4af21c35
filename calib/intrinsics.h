// Pinhole intrinsics and the incident map they imply (docs/reference.md "Incident map"):
// pixel column i, row j has centre (i + 0.5, j + 0.5); its ray is K^-1 [u, v, 1],
// normalised, z > 0. Maps are [H, W, 3] float.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "engine/graph/tensor.h"

namespace diffcalib::calib {

struct Intrinsics {
  double fx = 0, fy = 0, cx = 0, cy = 0;
  int64_t width = 0, height = 0;
  // The same camera seen through a resize of the image to width x height.
  Intrinsics rescaled(int64_t width, int64_t height) const;
  double fov_x_deg() const;
  double fov_y_deg() const;
};

HostTensor incident_map(const Intrinsics& k);

// Why `k` cannot be a camera (a focal length that is not a positive, finite number),
// or empty when it can.
std::string impossible_camera(const Intrinsics& k);
// What is possible but suspect about `k`: a principal point more than half the
// image beyond its edges. Empty when nothing is.
std::vector<std::string> camera_warnings(const Intrinsics& k);

}  // namespace diffcalib::calib
