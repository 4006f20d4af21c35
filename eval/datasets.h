// Evaluation datasets for `diffcalib eval`: images with their true cameras (and
// optional depth), from
//   - a folder of images with cameras.json ({"name.png": {"fx","fy","cx","cy"[,"depth"]}})
//     or one NAME.json per image (the same keys, or "K": 3x3);
//   - MonoCalib / WildCamera HDF5 files (a file, or a folder of .h5/.hdf5 files).
// Also the predictions an earlier `calibrate --out DIR` left, for scoring without a model.
#pragma once
#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "calib/intrinsics.h"
#include "engine/graph/tensor.h"
#include "engine/io/image.h"

namespace diffcalib::eval {

struct EvalSample {
  std::string name;   // unique within its dataset; also the predictions sub-folder
  io::LoadedImage image;
  calib::Intrinsics truth;
  HostTensor depth;   // [H, W] ground truth, empty when none
};

class DatasetReader {
 public:
  virtual ~DatasetReader() = default;
  virtual std::string name() const = 0;
  virtual size_t size() const = 0;
  virtual EvalSample load(size_t i, uint64_t max_pixels) const = 0;
};

// A folder or an HDF5 file (or a folder of them); throws naming the path when it is neither.
std::unique_ptr<DatasetReader> open_dataset(const std::string& path);

// A camera object of cameras.json: fx fy cx cy (or "K"), optional width and height.
calib::Intrinsics camera_from_json(const nlohmann::json& j, const std::string& where);

// Ground-truth depth files: .npy ([H, W] or [H, W, 1]) or a single-channel image (EXR).
HostTensor read_depth_file(const std::string& path);

struct Prediction {
  HostTensor incident;  // [h, w, 3] at the processing size
  HostTensor depth;     // [h, w], empty when none
};
// DIR/NAME/incident.npy and, where present, depth.npy.
Prediction read_prediction(const std::string& dir, const std::string& name);

// Bilinear resize of a [h, w] map to [H, W] (pixel centres aligned, edges clamped).
std::vector<float> resize_map(const HostTensor& m, int64_t W, int64_t H);

}  // namespace diffcalib::eval
