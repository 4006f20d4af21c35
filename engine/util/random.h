// The project's seeded generators, the same bits on every machine: xoshiro256**
// seeded through SplitMix64, and standard normals by Box-Muller (both outputs used,
// in order) computed in double and rounded to float. The pipeline's initial
// latents (--seed: member by member, incident latent first, then depth when it
// starts from noise, each in C order) and the solvers' RANSAC samples use them.
#pragma once
#include <cstddef>
#include <cstdint>
#include <vector>

namespace diffcalib::util {

// xoshiro256** (Blackman and Vigna), seeded through SplitMix64.
class Xoshiro256 {
 public:
  explicit Xoshiro256(uint64_t seed);
  uint64_t next();
  uint64_t below(uint64_t n) { return next() % n; }

 private:
  uint64_t s_[4];
};

class NormalGenerator {
 public:
  explicit NormalGenerator(uint64_t seed) : bits_(seed) {}
  float next();
  std::vector<float> take(size_t n);

 private:
  Xoshiro256 bits_;
  bool have_spare_ = false;
  double spare_ = 0;
};

}  // namespace diffcalib::util
