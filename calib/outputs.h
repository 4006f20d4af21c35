// The files `diffcalib calibrate` writes (docs/cli-and-model.md "Command line"): everything
// goes to a hidden staging folder first and is renamed into place at the end,
// intrinsics.json last, so a failed run leaves no partial result.
#pragma once
#include <nlohmann/json.hpp>

#include <string>

#include "calib/intrinsics.h"
#include "engine/graph/tensor.h"

namespace diffcalib::calib {

struct CalibrationResult {
  nlohmann::json intrinsics;  // the intrinsics.json object
  Intrinsics k;               // at the input image's size
  HostTensor incident;        // [H, W, 3] at processing size
  HostTensor depth;           // [H, W] at processing size (depth.npy)
  HostTensor points_depth;    // [H, W]: the depth the point cloud is made from
  HostTensor colour;          // [3, H, W] in [0, 1] at processing size (point colours)
  Intrinsics processing_k;    // at processing size (the point cloud's camera)
};

// Returns the intrinsics.json it wrote: r.intrinsics with "files", each file's size.
nlohmann::json write_outputs(const std::string& dir, const CalibrationResult& r);
// Removes the staging folders in dir that processes of this host left when they died
// mid-write (write_outputs does so before it writes).
void remove_abandoned_stages(const std::string& dir);
// COLMAP cameras.txt with one PINHOLE camera.
std::string colmap_cameras(const Intrinsics& k);

}  // namespace diffcalib::calib
