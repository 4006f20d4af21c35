// safetensors reader: https://github.com/huggingface/safetensors (format only).
#include <nlohmann/json.hpp>

#include <algorithm>
#include <cstring>
#include <fstream>
#include <string>
#include <tuple>
#include <vector>

#include "engine/error.h"
#include "engine/io/tensor_file.h"

namespace diffcalib::io {

namespace {

class SafetensorsFile : public TensorFile {
 public:
  explicit SafetensorsFile(const std::string& path) {
    file_ = std::make_unique<MappedFile>(path);
    const uint8_t* p = file_->data();
    const uint64_t size = file_->size();
    check(size >= 8, path, ": too short for a safetensors file (", size, " bytes)");
    uint64_t header_len = 0;
    for (int i = 7; i >= 0; --i) header_len = (header_len << 8) | p[i];
    check(header_len <= size - 8, path, ": header length ", header_len, " runs past the end of the file (", size,
          " bytes)");
    check(header_len <= (100ull << 20), path, ": header length ", header_len, " is implausibly large");
    nlohmann::json header;
    try {
      header = nlohmann::json::parse(p + 8, p + 8 + header_len);
    } catch (const nlohmann::json::exception& e) {
      fail(path, ": header is not valid JSON (", e.what(), ")");
    }
    check(header.is_object(), path, ": header is not a JSON object");
    const uint8_t* data = p + 8 + header_len;
    const uint64_t data_size = size - 8 - header_len;
    std::vector<std::tuple<uint64_t, uint64_t, std::string>> spans;  // begin, end, key
    for (auto& [key, entry] : header.items()) {
      if (key == "__metadata__") continue;
      auto where = path + ": tensor '" + key + "'";
      check(entry.is_object() && entry.contains("dtype") && entry.contains("shape") && entry.contains("data_offsets"),
            where, ": entry needs dtype, shape and data_offsets");
      check(entry["dtype"].is_string(), where, ": dtype is not a string");
      const std::string dtype = entry["dtype"];
      StoredTensor t;
      if (dtype == "F32") t.type = StoredType::f32;
      else if (dtype == "F16") t.type = StoredType::f16;
      else if (dtype == "BF16") t.type = StoredType::bf16;
      else if (dtype == "F64") t.type = StoredType::f64;
      else fail(where, ": unsupported dtype '", dtype, "' (F32, F16, BF16, F64 are)");
      check(entry["shape"].is_array(), where, ": shape is not a list");
      uint64_t n = 1;
      for (auto& d : entry["shape"]) {
        check(d.is_number_unsigned(), where, ": shape has a non-integer or negative dimension");
        uint64_t v = d.get<uint64_t>();
        check(v < (1ull << 40) && (v == 0 || n <= (1ull << 40) / v), where, ": shape is too large");
        n *= v;
        t.shape.push_back(static_cast<int64_t>(v));
      }
      auto& off = entry["data_offsets"];
      check(off.is_array() && off.size() == 2 && off[0].is_number_unsigned() && off[1].is_number_unsigned(), where,
            ": data_offsets must be two non-negative integers");
      uint64_t begin = off[0], end = off[1];
      check(begin <= end && end <= data_size, where, ": data_offsets [", begin, ", ", end,
            "] fall outside the data section (", data_size, " bytes)");
      check(end - begin == n * stored_type_size(t.type), where, ": ", end - begin, " bytes for shape ", t.shape,
            " of ", dtype);
      t.data = data + begin;
      t.span_elements = n;
      tensors_.emplace(key, std::move(t));
      spans.emplace_back(begin, end, key);
    }
    // The format's rule: the tensors tile the data section exactly, in order, with no
    // overlap and no gap; overlapping offsets would give two tensors the same bytes.
    std::sort(spans.begin(), spans.end());
    uint64_t at = 0;
    std::string previous;
    for (const auto& [begin, end, key] : spans) {
      check(begin >= at, path, ": tensors '", previous, "' and '", key, "' overlap (data_offsets)");
      check(begin == at, path, ": ", begin - at, " bytes before tensor '", key, "' belong to no tensor (data_offsets)");
      at = end;
      previous = key;
    }
    check(at == data_size, path, ": ", data_size - at, " bytes at the end of the data section belong to no tensor");
  }
};

}  // namespace

std::unique_ptr<TensorFile> open_safetensors(const std::string& path) { return std::make_unique<SafetensorsFile>(path); }

void write_safetensors(const std::string& path, const TensorFile& from, const std::vector<std::string>& keys,
                       DType as, const std::map<std::string, std::string>& metadata) {
  nlohmann::json header = nlohmann::json::object();
  if (!metadata.empty()) header["__metadata__"] = metadata;
  uint64_t at = 0;
  for (const std::string& key : keys) {
    const StoredTensor& t = from.at(key);
    const uint64_t bytes = static_cast<uint64_t>(numel(t.shape)) * dtype_size(as);
    header[key] = {{"dtype", as == DType::f16 ? "F16" : "F32"}, {"shape", t.shape}, {"data_offsets", {at, at + bytes}}};
    at += bytes;
  }
  std::string text = header.dump();
  text.append((8 - text.size() % 8) % 8, ' ');  // the data starts 8-byte aligned
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  check(static_cast<bool>(out), path, ": cannot write");
  uint8_t length[8];
  for (int i = 0; i < 8; ++i) length[i] = static_cast<uint8_t>(static_cast<uint64_t>(text.size()) >> (8 * i));
  out.write(reinterpret_cast<const char*>(length), 8);
  out.write(text.data(), static_cast<std::streamsize>(text.size()));
  for (const std::string& key : keys) {
    const std::vector<float> v = from.load(key);
    from.release(key);
    if (as == DType::f32) {
      out.write(reinterpret_cast<const char*>(v.data()), static_cast<std::streamsize>(v.size() * sizeof(float)));
    } else {
      std::vector<uint16_t> h(v.size());
      for (size_t i = 0; i < v.size(); ++i) h[i] = float_to_half(v[i]);
      out.write(reinterpret_cast<const char*>(h.data()), static_cast<std::streamsize>(h.size() * sizeof(uint16_t)));
    }
    check(static_cast<bool>(out), path, ": write error (disk full?)");
  }
  out.flush();
  check(static_cast<bool>(out), path, ": write error (disk full?)");
}

}  // namespace diffcalib::io
