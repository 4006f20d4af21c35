#include "engine/models/weights.h"

#include <filesystem>

#include "engine/error.h"

namespace diffcalib::models {

Weights::Weights(std::unique_ptr<io::TensorFile> file, DType dtype, std::string model_name, bool check_only)
    : file_(std::move(file)), dtype_(dtype), model_(std::move(model_name)), check_only_(check_only) {}

const io::StoredTensor& Weights::find(const std::string& key, const Shape& shape) {
  check(file_ != nullptr, "internal: Weights::find without a file");
  check(file_->contains(key), model_, ": checkpoint ", file_->path(), " has no tensor '", key, "' (expected shape ",
        shape, ")");
  const io::StoredTensor& t = file_->at(key);
  check(t.shape == shape, model_, ": tensor '", key, "' has shape ", t.shape, " but the config implies ", shape);
  check(used_.insert(key).second, model_, ": tensor '", key, "' used twice");
  parameters_ += static_cast<uint64_t>(numel(shape));
  return t;
}

Value Weights::get(Graph& g, const std::string& key, const Shape& shape) {
  if (!file_) {
    parameters_ += static_cast<uint64_t>(numel(shape));
    return g.shape_only_param(key, shape, dtype_);
  }
  const io::StoredTensor& t = find(key, shape);
  if (check_only_) return g.shape_only_param(key, shape, dtype_);
  return g.param(key, shape, io::to_float(t, key), dtype_);
}

Value Weights::get_rows(Graph& g, const std::string& key, const Shape& shape, int64_t rows) {
  if (!file_) {
    parameters_ += static_cast<uint64_t>(numel(shape));
    Shape part = shape;
    part[0] = rows;
    return g.shape_only_param(key, part, dtype_);
  }
  const io::StoredTensor& t = find(key, shape);
  Shape part = shape;
  part[0] = rows;
  if (check_only_) return g.shape_only_param(key, part, dtype_);
  std::vector<float> all = io::to_float(t, key);
  all.resize(static_cast<size_t>(numel(part)));
  return g.param(key + "[:" + std::to_string(rows) + "]", part, std::move(all), dtype_);
}

void Weights::check_all_used() const {
  if (!file_) return;
  std::string extra;
  int n = 0;
  for (const auto& [key, t] : file_->tensors())
    if (!used_.count(key)) {
      if (n < 5) extra += (n ? ", '" : "'") + key + "' " + to_string(t.shape);
      ++n;
    }
  check(n == 0, model_, ": checkpoint ", file_->path(), " has ", n, " tensor(s) the config does not use: ", extra,
        n > 5 ? ", ..." : "");
}

io::StoredType Weights::file_dtype() const {
  return !file_ || file_->tensors().empty() ? io::StoredType::f32 : file_->tensors().begin()->second.type;
}

std::unique_ptr<io::TensorFile> open_checkpoint(const std::string& folder) {
  namespace fs = std::filesystem;
  for (const char* name : {"diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin"}) {
    fs::path p = fs::path(folder) / name;
    if (fs::exists(p)) return io::open_tensor_file(p.string());
  }
  fail(folder, ": no diffusion_pytorch_model.safetensors or .bin");
}

}  // namespace diffcalib::models
