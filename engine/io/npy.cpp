#include "engine/io/npy.h"

#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <unistd.h>

#include "engine/error.h"
#include "engine/io/tensor_file.h"

namespace diffcalib::io {

namespace {

// The value of `key` in the header's Python dict literal, as raw text.
std::string field(const std::string& header, const std::string& key, const std::string& path) {
  size_t k = header.find("'" + key + "'");
  check(k != std::string::npos, path, ": .npy header has no '", key, "'");
  size_t colon = header.find(':', k);
  check(colon != std::string::npos, path, ": malformed .npy header");
  size_t b = header.find_first_not_of(' ', colon + 1);
  check(b != std::string::npos, path, ": malformed .npy header");
  size_t e;
  if (header[b] == '(') e = header.find(')', b) + 1;
  else if (header[b] == '\'') e = header.find('\'', b + 1) + 1;
  else e = header.find_first_of(",}", b);
  check(e != std::string::npos && e > b, path, ": malformed .npy header");
  return header.substr(b, e - b);
}

}  // namespace

HostTensor read_npy(const std::string& path) {
  MappedFile f(path);
  const uint8_t* p = f.data();
  const size_t n = f.size();
  check(n >= 10 && std::memcmp(p, "\x93NUMPY", 6) == 0, path, ": not a .npy file");
  const int major = p[6];
  size_t header_len, start;
  if (major == 1) {
    header_len = p[8] | (p[9] << 8);
    start = 10;
  } else {
    check(major == 2 || major == 3, path, ": unsupported .npy version ", major);
    check(n >= 12, path, ": truncated .npy header");
    header_len = p[8] | (p[9] << 8) | (p[10] << 16) | (static_cast<size_t>(p[11]) << 24);
    start = 12;
  }
  check(header_len <= n - start && header_len < (1 << 20), path, ": .npy header runs past the end of the file");
  std::string header(reinterpret_cast<const char*>(p + start), header_len);
  std::string descr = field(header, "descr", path);
  std::string order = field(header, "fortran_order", path);
  std::string shape_text = field(header, "shape", path);
  check(order == "False", path, ": Fortran-ordered arrays are not supported");
  StoredTensor t;
  if (descr == "'<f4'" || descr == "'=f4'") t.type = StoredType::f32;
  else if (descr == "'<f2'" || descr == "'=f2'") t.type = StoredType::f16;
  else if (descr == "'<f8'" || descr == "'=f8'") t.type = StoredType::f64;
  else fail(path, ": unsupported dtype ", descr, " (float32, float16 or float64 little-endian)");
  check(shape_text.size() >= 2 && shape_text.front() == '(' && shape_text.back() == ')', path, ": bad shape ",
        shape_text);
  uint64_t count = 1;
  std::string dims = shape_text.substr(1, shape_text.size() - 2);
  size_t at = 0;
  while (at < dims.size()) {
    size_t comma = dims.find(',', at);
    std::string d = dims.substr(at, comma == std::string::npos ? std::string::npos : comma - at);
    d.erase(0, d.find_first_not_of(' '));
    d.erase(d.find_last_not_of(' ') + 1);
    if (!d.empty()) {
      check(d.find_first_not_of("0123456789") == std::string::npos && d.size() < 12, path, ": bad shape ", shape_text);
      int64_t v = std::stoll(d);
      check(v == 0 || count <= (1ull << 40) / static_cast<uint64_t>(v), path, ": shape ", shape_text, " is too large");
      count *= static_cast<uint64_t>(v);
      t.shape.push_back(v);
    }
    if (comma == std::string::npos) break;
    at = comma + 1;
  }
  const size_t data_at = start + header_len;
  check(count * stored_type_size(t.type) <= n - data_at, path, ": data is shorter than shape ", shape_text, " needs");
  t.data = p + data_at;
  t.span_elements = count;
  HostTensor out;
  out.shape = t.shape;
  if (out.shape.empty()) out.shape = {1};
  out.data = to_float(t, path);
  return out;
}

void write_npy(const std::string& path, const HostTensor& t) {
  std::string shape = "(";
  for (size_t i = 0; i < t.shape.size(); ++i) shape += std::to_string(t.shape[i]) + (t.shape.size() == 1 || i + 1 < t.shape.size() ? "," : "");
  shape += ")";
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': " + shape + ", }";
  size_t total = 10 + header.size() + 1;
  header.append((64 - total % 64) % 64, ' ');
  header += '\n';
  std::string tmp = path + ".tmp." + std::to_string(::getpid());
  {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    check(static_cast<bool>(f), path, ": cannot write");
    f.write("\x93NUMPY\x01\x00", 8);
    uint16_t len = static_cast<uint16_t>(header.size());
    char l[2] = {static_cast<char>(len & 0xff), static_cast<char>(len >> 8)};
    f.write(l, 2);
    f.write(header.data(), static_cast<std::streamsize>(header.size()));
    f.write(reinterpret_cast<const char*>(t.data.data()), static_cast<std::streamsize>(t.data.size() * sizeof(float)));
    check(static_cast<bool>(f), path, ": write failed");
  }
  std::filesystem::rename(tmp, path);
}

}  // namespace diffcalib::io
