// MonoCalib / WildCamera evaluation files (HDF5, read with Debian's libhdf5).
// A sample is a group (or the file's root) holding
//   color      the encoded image file (JPEG/PNG bytes) as a 1-D uint8 dataset or an opaque scalar
//   intrinsic  the 3x3 camera matrix K (any float type)
//   depth      optional ground-truth depth [H, W] (or [H, W, 1]), metres; 0 or non-finite = no data
// One file may hold one sample at its root or one per group at any depth.
#pragma once
#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "engine/graph/tensor.h"

namespace diffcalib::eval {

struct MonoCalibSample {
  std::string name;            // the group's path inside the file ("/" for the root)
  std::vector<uint8_t> color;  // encoded image bytes
  std::array<double, 9> K{};   // row-major
  HostTensor depth;            // [H, W], empty when the sample has none
};

// Paths of the groups that hold `color` and `intrinsic`, in sorted order.
std::vector<std::string> list_monocalib_samples(const std::string& path);
MonoCalibSample read_monocalib_sample(const std::string& path, const std::string& group);

}  // namespace diffcalib::eval
