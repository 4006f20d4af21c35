#include "engine/util/random.h"

#include <cmath>

namespace diffcalib::util {

Xoshiro256::Xoshiro256(uint64_t seed) {
  uint64_t x = seed;
  for (auto& s : s_) {  // SplitMix64
    x += 0x9e3779b97f4a7c15ull;
    uint64_t z = x;
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    s = z ^ (z >> 31);
  }
}

uint64_t Xoshiro256::next() {
  auto rotl = [](uint64_t v, int k) { return (v << k) | (v >> (64 - k)); };
  const uint64_t result = rotl(s_[1] * 5, 7) * 9;
  const uint64_t t = s_[1] << 17;
  s_[2] ^= s_[0];
  s_[3] ^= s_[1];
  s_[1] ^= s_[2];
  s_[0] ^= s_[3];
  s_[2] ^= t;
  s_[3] = rotl(s_[3], 45);
  return result;
}

float NormalGenerator::next() {
  if (have_spare_) {
    have_spare_ = false;
    return static_cast<float>(spare_);
  }
  // u1 in (0, 1], u2 in [0, 1): 53-bit uniforms
  const double u1 = (static_cast<double>(bits_.next() >> 11) + 1.0) * 0x1.0p-53;
  const double u2 = static_cast<double>(bits_.next() >> 11) * 0x1.0p-53;
  const double r = std::sqrt(-2.0 * std::log(u1));
  const double a = 2.0 * M_PI * u2;
  spare_ = r * std::sin(a);
  have_spare_ = true;
  return static_cast<float>(r * std::cos(a));
}

std::vector<float> NormalGenerator::take(size_t n) {
  std::vector<float> v(n);
  for (auto& x : v) x = next();
  return v;
}

}  // namespace diffcalib::util
