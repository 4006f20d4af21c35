// A coloured point cloud from the depth map and the estimated intrinsics, and its
// exporters: binary PLY (float xyz, uchar rgb) and glTF 2.0 binary (a POINTS mesh
// with COLOR_0 and a perspective camera with the estimated field of view).
//
// Depth shift: DiffCalib's depth is affine-invariant (known up to scale and
// shift), and the reference's shift network was never loaded. We map the
// relative depth d in [0, 1] (min-max normalised, 0 nearest) to
// Z = near + (far - near) d with near = 1, far = 4 (a far/near ratio of 4),
// recorded in intrinsics.json as "depth_to_points"; units are relative.
#pragma once
#include <string>
#include <vector>

#include "calib/intrinsics.h"
#include "engine/graph/tensor.h"

namespace diffcalib::calib {

struct PointCloud {
  std::vector<float> xyz;    // OpenCV camera frame: x right, y down, z forward
  std::vector<uint8_t> rgb;
  size_t size() const { return xyz.size() / 3; }
};

struct DepthToPoints {
  double near = 1.0, far = 4.0;
};

// depth: [H, W] in [-1, 1] (depth.npy); colour: [3, H, W] in [0, 1]; k at H x W.
PointCloud make_point_cloud(const HostTensor& depth, const HostTensor& colour, const Intrinsics& k,
                            const DepthToPoints& d = {});
void write_ply(const std::string& path, const PointCloud& pc);
// The camera sits at the origin looking down -Z (glTF's convention; points are converted).
// A glTF camera has a field of view and an aspect ratio only: the camera's extras hold
// the whole pinhole camera at the photo's size (`image_k`: fx fy cx cy width height
// and K, OpenCV's pixel convention, no distortion), which importers can restore
// (docs/embedding.md, "glTF").
void write_glb(const std::string& path, const PointCloud& pc, const Intrinsics& k, const Intrinsics& image_k);

}  // namespace diffcalib::calib
