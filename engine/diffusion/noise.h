// The documented generator behind --seed: xoshiro256** seeded through
// SplitMix64, standard normals by Box-Muller (both outputs used, in order),
// computed in double and rounded to float. Initial latents are drawn member by
// member, incident latent first, then (when it starts from noise) depth, each in
// C order. The same seed gives the same latents on every machine.
#pragma once
#include <cstddef>
#include <cstdint>
#include <vector>

namespace diffcalib::diffusion {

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

}  // namespace diffcalib::diffusion
