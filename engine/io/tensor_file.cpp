#include "engine/io/tensor_file.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cerrno>
#include <cstring>

#include "engine/error.h"

namespace diffcalib::io {

const char* stored_type_name(StoredType t) {
  switch (t) {
    case StoredType::f32: return "F32";
    case StoredType::f16: return "F16";
    case StoredType::bf16: return "BF16";
    case StoredType::f64: return "F64";
  }
  return "?";
}

size_t stored_type_size(StoredType t) {
  switch (t) {
    case StoredType::f32: return 4;
    case StoredType::f16: return 2;
    case StoredType::bf16: return 2;
    case StoredType::f64: return 8;
  }
  return 0;
}

MappedFile::MappedFile(const std::string& path) : path_(path) {
  int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) fail(path, ": cannot open (", std::strerror(errno), ")");
  struct stat st;
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    fail(path, ": not a regular file");
  }
  size_ = static_cast<size_t>(st.st_size);
  if (size_ > 0) {
    void* p = ::mmap(nullptr, size_, PROT_READ, MAP_PRIVATE, fd, 0);
    if (p == MAP_FAILED) {
      ::close(fd);
      fail(path, ": cannot map (", std::strerror(errno), ")");
    }
    data_ = static_cast<const uint8_t*>(p);
  }
  ::close(fd);
}

void MappedFile::release(const uint8_t* p, uint64_t bytes) const {
  if (bytes == 0 || p < data_ || p >= data_ + size_) return;
  const uint64_t page = static_cast<uint64_t>(::sysconf(_SC_PAGESIZE));
  const uint64_t begin = (static_cast<uint64_t>(p - data_) + page - 1) / page * page;  // whole pages inside
  const uint64_t end = std::min<uint64_t>(size_, static_cast<uint64_t>(p - data_) + bytes) / page * page;
  if (end > begin) ::madvise(const_cast<uint8_t*>(data_) + begin, end - begin, MADV_DONTNEED);
}

void TensorFile::release(const std::string& key) const {
  const StoredTensor& t = at(key);
  file_->release(t.data, t.span_elements * stored_type_size(t.type));
}

MappedFile::~MappedFile() {
  if (data_) ::munmap(const_cast<uint8_t*>(data_), size_);
}

const StoredTensor& TensorFile::at(const std::string& key) const {
  auto it = tensors_.find(key);
  check(it != tensors_.end(), path(), ": no tensor named '", key, "'");
  return it->second;
}

namespace {

float element(const uint8_t* p, StoredType t) {
  switch (t) {
    case StoredType::f32: {
      float v;
      std::memcpy(&v, p, 4);
      return v;
    }
    case StoredType::f16: {
      uint16_t h;
      std::memcpy(&h, p, 2);
      return half_to_float(h);
    }
    case StoredType::bf16: {
      uint16_t h;
      std::memcpy(&h, p, 2);
      return std::bit_cast<float>(static_cast<uint32_t>(h) << 16);
    }
    case StoredType::f64: {
      double v;
      std::memcpy(&v, p, 8);
      return static_cast<float>(v);
    }
  }
  return 0;
}

}  // namespace

std::vector<float> to_float(const StoredTensor& t, const std::string& key) {
  const int64_t n = numel(t.shape);
  const size_t es = stored_type_size(t.type);
  std::vector<float> out(static_cast<size_t>(n));
  if (t.stride.empty()) {
    check(static_cast<uint64_t>(n) <= t.span_elements, key, ": data is shorter than its shape ", t.shape);
    for (int64_t i = 0; i < n; ++i) out[static_cast<size_t>(i)] = element(t.data + static_cast<size_t>(i) * es, t.type);
    return out;
  }
  const size_t r = t.shape.size();
  std::vector<int64_t> idx(r, 0);
  for (int64_t i = 0; i < n; ++i) {
    int64_t off = 0;
    for (size_t d = 0; d < r; ++d) off += idx[d] * t.stride[d];
    check(off >= 0 && static_cast<uint64_t>(off) < t.span_elements, key, ": stride reaches outside its storage");
    out[static_cast<size_t>(i)] = element(t.data + static_cast<size_t>(off) * es, t.type);
    for (size_t d = r; d-- > 0;) {
      if (++idx[d] < t.shape[d]) break;
      idx[d] = 0;
    }
  }
  return out;
}

std::unique_ptr<TensorFile> open_tensor_file(const std::string& path) {
  const std::string ext = ".safetensors";
  if (path.size() >= ext.size() && path.compare(path.size() - ext.size(), ext.size(), ext) == 0)
    return open_safetensors(path);
  return open_torch(path);
}

}  // namespace diffcalib::io
