// Zip archives read from a memory-mapped file: the central directory (zip64
// included) and entries stored or deflated. Every offset and size is checked
// against the file. Used by the PyTorch reader (stored entries, read in place)
// and by `diffcalib model import` (the release's zipped U-Net).
#pragma once
#include <cstdint>
#include <map>
#include <string>

#include "engine/io/tensor_file.h"

namespace diffcalib::io {

struct ZipEntry {
  uint32_t method = 0;          // 0 stored, 8 deflated
  uint64_t compressed = 0;      // bytes at data
  uint64_t size = 0;            // bytes once extracted
  uint32_t crc32 = 0;
  const uint8_t* data = nullptr;  // the entry's (compressed) bytes within the mapped file
};

class ZipArchive {
 public:
  // Throws diffcalib::Error naming the file for anything that is not a whole zip archive.
  explicit ZipArchive(const MappedFile& f);
  const std::map<std::string, ZipEntry>& entries() const { return entries_; }
  // Writes an entry's bytes to `path`, inflating a deflated one in pieces, and
  // checks their count and CRC-32; throws naming the archive and the entry.
  void extract(const std::string& name, const std::string& path) const;

 private:
  const MappedFile& f_;
  std::map<std::string, ZipEntry> entries_;
};

}  // namespace diffcalib::io
