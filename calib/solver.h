// Intrinsics from an incident map. With a = x/z and b = y/z per pixel, the
// pinhole model is two lines: u = fx a + cx and v = fy b + cy.
//   4-DoF: the reference's two independent RANSAC line fits (WildCamera /
//          DiffCalib calibrator.py), then least squares on the inliers, repeated
//          until the inlier set stops changing.
//   1-DoF: principal point at the centre, fy = aspect * fx; the focal length found
//          by the reference's search, then refined by least squares on the inliers.
// Residuals are in ray-tangent units: |(u - cx) / fx - a|.
#pragma once
#include <cstdint>
#include <vector>

#include "calib/intrinsics.h"

namespace diffcalib::calib {

struct SolverOptions {
  double threshold = 0.02;   // inlier residual, ray-tangent units
  int samples = 40000;       // random pixels used
  int hypotheses = 2048;     // two-point hypotheses per axis
  uint64_t seed = 0;         // RANSAC's pixel and pair sampling
  bool refine = true;        // off with --reference-quirks
  bool quantize_8bit = false;  // reference quirk: uint8((v + 1) / 2 * 255), then k / 255 * 2 - 1
  double aspect = 1.0;       // 1-DoF: fy / fx (W/H for a square resize of a W x H image)
  // The map was truncated to 8 bits as the reference does: move each value to the
  // centre of its bin (+1/255) before solving, which removes the truncation's bias.
  bool debias_8bit = false;
};

struct Solution {
  Intrinsics k;
  double inlier_ratio_x = 0, inlier_ratio_y = 0;
  int refinement_iterations = 0;
};

// map: [H, W, 3] at the processing size.
Solution solve_4dof(const HostTensor& map, const SolverOptions& o = {});
Solution solve_1dof(const HostTensor& map, const SolverOptions& o = {});
// Several maps of one camera (same size) pooled into one solve: the samples of
// every map feed the same line fits (--shared).
Solution solve_4dof(const std::vector<HostTensor>& maps, const SolverOptions& o = {});
Solution solve_1dof(const std::vector<HostTensor>& maps, const SolverOptions& o = {});

// The reference's 8-bit truncation of an incident map (docs/reference.md step 6 quirk).
HostTensor quantize_8bit(const HostTensor& map);

}  // namespace diffcalib::calib
