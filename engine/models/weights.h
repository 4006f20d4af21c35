// A checkpoint's tensors handed to a model builder as graph parameters. Every
// tensor must be used exactly once and have the shape the config implies:
// a missing, extra or mis-shaped tensor is an error naming the key and shapes.
// Keys and shapes are checked as the graph is built; the values are lazy
// parameters, read from the mapped file (or drawn) only when an executor uploads
// them, one tensor at a time.
#pragma once
#include <memory>
#include <set>
#include <string>

#include "engine/graph/graph.h"
#include "engine/io/tensor_file.h"

namespace diffcalib::models {

class Weights {
 public:
  // dtype: how parameters are stored on the device (fp16/bf16 files convert on load).
  // Without a file, every parameter is shape-only (graphs built to be measured).
  // With check_only, shapes are checked against the file but no values are read.
  Weights(std::unique_ptr<io::TensorFile> file, DType dtype, std::string model_name, bool check_only = false);
  // Random values instead of a checkpoint (benchmarks): PyTorch's default
  // initialisation, uniform in +-1/sqrt(fan_in) for weights of rank 2 and up, 1
  // for 1-D "weight" (norm scales), 0 for other 1-D tensors (biases); the same
  // key always gets the same values.
  static Weights random(DType dtype, std::string model_name, uint64_t seed = 1);
  // A parameter with this key and exactly this shape.
  Value get(Graph& g, const std::string& key, const Shape& shape);
  // The same, for when only the first `rows` of dimension 0 are needed (the mean half of quant_conv).
  Value get_rows(Graph& g, const std::string& key, const Shape& shape, int64_t rows);
  bool has(const std::string& key) const { return file_ && file_->contains(key); }
  // Throws when some tensor of the file was never asked for.
  void check_all_used() const;
  uint64_t parameter_count() const { return parameters_; }
  io::StoredType file_dtype() const;
  const io::TensorFile& file() const { return *file_; }

 private:
  const io::StoredTensor& find(const std::string& key, const Shape& shape);
  static std::vector<float> random_values(uint64_t seed, const std::string& key, const Shape& shape);
  // get and get_rows: the first `rows` of dimension 0 (all when -1), shape-only
  // without a file or when only checking, else a lazy parameter.
  Value take(Graph& g, const std::string& key, const Shape& shape, int64_t rows);
  std::shared_ptr<const io::TensorFile> file_;  // shared with the lazy parameters' sources
  DType dtype_;
  std::string model_;
  bool check_only_ = false;
  bool random_ = false;
  uint64_t seed_ = 0;
  std::set<std::string> used_;
  uint64_t parameters_ = 0;
};

// The checkpoint in a diffusers model folder: diffusion_pytorch_model.safetensors, else .bin.
std::unique_ptr<io::TensorFile> open_checkpoint(const std::string& folder);

}  // namespace diffcalib::models
