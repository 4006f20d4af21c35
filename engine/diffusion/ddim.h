// DDIM exactly as diffusers' DDIMScheduler (0.25) for a scheduler_config.json:
// betas (linear / scaled_linear), timestep spacing (leading / trailing /
// linspace), steps_offset, set_alpha_to_one, epsilon / v / sample prediction,
// eta = 0. All arithmetic in fp32 in the order diffusers does it, so a step on the
// host reproduces torch's bit for bit.
#pragma once
#include <span>
#include <string>
#include <vector>

#include "engine/io/config.h"

namespace diffcalib::diffusion {

enum class Prediction { epsilon, v, sample };

class DdimScheduler {
 public:
  static DdimScheduler from_config(const io::Config& c);
  // The timesteps of an `steps`-step run, in the order they are visited.
  std::vector<int> timesteps(int steps) const;
  // x_{t-1} from x_t and the model's output at t (in place on `sample`).
  void step(std::span<const float> model_output, int timestep, int steps, std::span<float> sample) const;
  float alpha_cumprod(int t) const { return alphas_cumprod_.at(static_cast<size_t>(t)); }
  float final_alpha_cumprod() const { return final_alpha_cumprod_; }
  Prediction prediction() const { return prediction_; }
  int train_timesteps() const { return static_cast<int>(alphas_cumprod_.size()); }

 private:
  std::vector<float> alphas_cumprod_;
  float final_alpha_cumprod_ = 1.0f;
  Prediction prediction_ = Prediction::epsilon;
  std::string spacing_ = "leading";
  int steps_offset_ = 0;
};

}  // namespace diffcalib::diffusion
