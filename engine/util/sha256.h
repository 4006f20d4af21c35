// SHA-256 (FIPS 180-4), for the source hashes a model folder records
// (diffcalib.json's "sources") and `diffcalib model check`.
#pragma once
#include <array>
#include <cstddef>
#include <cstdint>
#include <string>

namespace diffcalib::util {

class Sha256 {
 public:
  Sha256();
  void update(const void* data, size_t size);
  // The digest of everything given, as 64 lowercase hex digits; ends the hash.
  std::string hex();

 private:
  void block(const uint8_t* p);
  std::array<uint32_t, 8> h_;
  std::array<uint8_t, 64> buffer_{};
  size_t buffered_ = 0;
  uint64_t bytes_ = 0;
};

// The SHA-256 of a file's bytes, read in pieces; throws diffcalib::Error naming the
// file where it cannot be read.
std::string sha256_of_file(const std::string& path);

}  // namespace diffcalib::util
