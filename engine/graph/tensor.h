// Tensor metadata shared by the graph, the ops and the host: shapes, dtypes,
// fp16 conversion and a host tensor used by CPU references and tests.
#pragma once
#include <cstdint>
#include <cstring>
#include <initializer_list>
#include <ostream>
#include <string>
#include <vector>

#include "engine/error.h"

namespace diffcalib {

enum class DType { f32, f16 };

inline size_t dtype_size(DType t) { return t == DType::f16 ? 2 : 4; }
inline const char* dtype_name(DType t) { return t == DType::f16 ? "f16" : "f32"; }

using Shape = std::vector<int64_t>;

inline int64_t numel(const Shape& s) {
  int64_t n = 1;
  for (int64_t d : s) n *= d;
  return n;
}

std::string to_string(const Shape& s);

// IEEE binary16 <-> binary32, round to nearest even (as PyTorch's .half()).
uint16_t float_to_half(float f);
float half_to_float(uint16_t h);
inline float round_to_half(float f) { return half_to_float(float_to_half(f)); }

// A dense row-major (C order) float tensor on the host.
struct HostTensor {
  Shape shape;
  std::vector<float> data;
  HostTensor() = default;
  explicit HostTensor(Shape s, float fill = 0.0f) : shape(std::move(s)), data(static_cast<size_t>(diffcalib::numel(shape)), fill) {}
  HostTensor(Shape s, std::vector<float> d) : shape(std::move(s)), data(std::move(d)) {}
  int64_t numel() const { return diffcalib::numel(shape); }
  float& operator[](size_t i) { return data[i]; }
  float operator[](size_t i) const { return data[i]; }
};

// How far `got` is from `want`: the largest |got - want| (infinite for a NaN or a
// shape mismatch) and the largest |want|, for tolerances atol + rtol * max_ref
// (the op tests and `diffcalib info --check`).
struct Diff {
  double max_abs = 0, max_ref = 0;
};
Diff compare(const HostTensor& got, const HostTensor& want);

}  // namespace diffcalib
