// libFuzzer harness helpers: the readers take paths (they memory-map files), so
// each input is written to a per-process file in /dev/shm first.
#pragma once
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <string>

namespace diffcalib::fuzz {

inline std::string input_file(const uint8_t* data, size_t size, const char* ext) {
  static const std::string path = "/dev/shm/diffcalib-fuzz-" + std::to_string(::getpid()) + ext;
  FILE* f = std::fopen(path.c_str(), "wb");
  if (!f) __builtin_trap();
  if (size) std::fwrite(data, 1, size, f);
  std::fclose(f);
  return path;
}

}  // namespace diffcalib::fuzz
