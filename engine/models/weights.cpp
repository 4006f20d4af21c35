#include "engine/models/weights.h"

#include <cmath>
#include <filesystem>
#include <functional>
#include <random>

#include "engine/error.h"

namespace diffcalib::models {

Weights::Weights(std::unique_ptr<io::TensorFile> file, DType dtype, std::string model_name, bool check_only)
    : file_(std::move(file)), dtype_(dtype), model_(std::move(model_name)), check_only_(check_only) {}

Weights Weights::random(DType dtype, std::string model_name, uint64_t seed) {
  Weights w(nullptr, dtype, std::move(model_name));
  w.random_ = true;
  w.seed_ = seed;
  return w;
}

std::vector<float> Weights::random_values(uint64_t seed, const std::string& key, const Shape& shape) {
  std::vector<float> v(static_cast<size_t>(numel(shape)));
  if (shape.size() == 1) {
    const bool scale = key.size() >= 6 && key.compare(key.size() - 6, 6, "weight") == 0;
    std::fill(v.begin(), v.end(), scale ? 1.0f : 0.0f);
    return v;
  }
  const double fan_in = static_cast<double>(numel(shape) / shape[0]);
  std::mt19937_64 rng(seed ^ std::hash<std::string>{}(key));
  std::uniform_real_distribution<float> u(static_cast<float>(-1 / std::sqrt(fan_in)),
                                          static_cast<float>(1 / std::sqrt(fan_in)));
  for (float& x : v) x = u(rng);
  return v;
}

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

Value Weights::get(Graph& g, const std::string& key, const Shape& shape) { return take(g, key, shape, -1); }

Value Weights::get_rows(Graph& g, const std::string& key, const Shape& shape, int64_t rows) {
  return take(g, key, shape, rows);
}

Value Weights::take(Graph& g, const std::string& key, const Shape& shape, int64_t rows) {
  Shape part = shape;
  if (rows >= 0) part[0] = rows;
  if (!random_) {
    if (!file_) {
      parameters_ += static_cast<uint64_t>(numel(shape));
      return g.shape_only_param(key, part, dtype_);
    }
    find(key, shape);
    if (check_only_) return g.shape_only_param(key, part, dtype_);
  } else {
    parameters_ += static_cast<uint64_t>(numel(shape));
  }
  // a lazy parameter: the values are read (or drawn) as the executor uploads them
  const size_t count = static_cast<size_t>(numel(part));
  std::function<std::vector<float>()> source;
  if (random_) {
    source = [seed = seed_, key, shape, count] {
      std::vector<float> v = random_values(seed, key, shape);
      v.resize(count);
      return v;
    };
  } else {
    source = [file = file_, t = &file_->at(key), key, count] {
      std::vector<float> v = io::to_float(*t, key);
      v.resize(count);
      return v;
    };
  }
  const std::string name = rows >= 0 ? key + "[:" + std::to_string(rows) + "]" : key;
  return g.lazy_param(name, part, std::move(source), dtype_);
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
