// Pinhole intrinsics and the incident map they imply (docs/reference.md "Incident map"):
// pixel column i, row j has centre (i + 0.5, j + 0.5); its ray is K^-1 [u, v, 1],
// normalised, z > 0. Maps are [H, W, 3] float.
#pragma once
#include <cstdint>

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

}  // namespace diffcalib::calib
