// Tensors stored in a file: what the checkpoint readers (safetensors, torch
// zip-pickle) return. Data stays in the memory-mapped file until converted.
#pragma once
#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "engine/graph/tensor.h"

namespace diffcalib::io {

enum class StoredType { f32, f16, bf16, f64 };
const char* stored_type_name(StoredType t);
size_t stored_type_size(StoredType t);

// A read-only memory map of a whole file; throws Error naming the file.
class MappedFile {
 public:
  explicit MappedFile(const std::string& path);
  ~MappedFile();
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;
  const uint8_t* data() const { return data_; }
  size_t size() const { return size_; }
  const std::string& path() const { return path_; }
  // Drops the pages of [p, p + bytes) from this process's memory (they are read
  // again from the file if touched): one pass over a file larger than memory then
  // holds a piece at a time.
  void release(const uint8_t* p, uint64_t bytes) const;

 private:
  std::string path_;
  const uint8_t* data_ = nullptr;
  size_t size_ = 0;
};

struct StoredTensor {
  Shape shape;                  // may be empty for a scalar
  std::vector<int64_t> stride;  // in elements; empty means contiguous
  StoredType type = StoredType::f32;
  const uint8_t* data = nullptr;  // first element (within a MappedFile)
  uint64_t span_elements = 0;     // elements addressable from data (bounds for strided reads)
};

// Converts to float32 in C order, following strides; checks every index against span_elements.
std::vector<float> to_float(const StoredTensor& t, const std::string& key);

// A named set of tensors backed by one mapped file.
class TensorFile {
 public:
  virtual ~TensorFile() = default;
  const std::map<std::string, StoredTensor>& tensors() const { return tensors_; }
  const std::string& path() const { return file_->path(); }
  bool contains(const std::string& key) const { return tensors_.count(key) > 0; }
  const StoredTensor& at(const std::string& key) const;
  std::vector<float> load(const std::string& key) const { return to_float(at(key), key); }
  // MappedFile::release for one tensor's bytes, once it has been read.
  void release(const std::string& key) const;

 protected:
  std::unique_ptr<MappedFile> file_;
  std::map<std::string, StoredTensor> tensors_;
};

// safetensors: 8-byte little-endian header length, JSON header, data. Every
// offset and size is checked against the file.
std::unique_ptr<TensorFile> open_safetensors(const std::string& path);
// Writes `keys` of `from` to a new safetensors file at `path`, in C order, as fp32
// or fp16 (`as`), one tensor in memory at a time; the header's "__metadata__" holds
// `metadata`. Throws naming the file where it cannot be written.
void write_safetensors(const std::string& path, const TensorFile& from, const std::vector<std::string>& keys,
                       DType as, const std::map<std::string, std::string>& metadata = {});
// PyTorch's zip + pickle format (.bin, .pt, .ckpt), restricted: see torch_pickle.cpp.
std::unique_ptr<TensorFile> open_torch(const std::string& path);
// By extension (.safetensors, else torch).
std::unique_ptr<TensorFile> open_tensor_file(const std::string& path);

}  // namespace diffcalib::io
