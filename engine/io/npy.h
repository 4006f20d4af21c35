// NumPy .npy files (format versions 1-3): float32/float16/float64, C order, read
// fully checked; written as float32.
#pragma once
#include <string>

#include "engine/graph/tensor.h"

namespace diffcalib::io {

HostTensor read_npy(const std::string& path);
// Writes atomically (temporary file + rename).
void write_npy(const std::string& path, const HostTensor& t);

}  // namespace diffcalib::io
