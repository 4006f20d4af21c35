#include "engine/diffusion/ddim.h"

#include <cmath>

#include "engine/error.h"

namespace diffcalib::diffusion {

namespace {

// torch.linspace for float32 as PyTorch's CPU kernel computes it (verified
// against PyTorch 1.13): step = (end - start) / (n - 1) in fp32; elements are made
// in pairs of 8-lane vectors whose first lane is fma(step, i, start) (or counted
// back from the end for the second half) and whose other lanes add step * lane;
// the tail that does not fill a pair is scalar fma.
std::vector<float> linspace_f32(float start, float end, int n) {
  std::vector<float> v(static_cast<size_t>(n));
  if (n == 1) {
    v[0] = start;
    return v;
  }
  const float step = (end - start) / static_cast<float>(n - 1);
  const int half = n / 2;
  auto first = [&](int i) {
    return i < half ? std::fma(step, static_cast<float>(i), start) : std::fma(-step, static_cast<float>(n - i - 1), end);
  };
  constexpr int kLanes = 8;
  int i = 0;
  for (; i + 2 * kLanes <= n; i += kLanes) {
    const float base = first(i);
    for (int l = 0; l < kLanes; ++l) {
      const float offset = step * static_cast<float>(l);
      v[static_cast<size_t>(i + l)] = base + offset;
    }
  }
  for (; i < n; ++i) v[static_cast<size_t>(i)] = first(i);
  return v;
}

}  // namespace

DdimScheduler DdimScheduler::from_config(const io::Config& c) {
  DdimScheduler s;
  const int n = static_cast<int>(c.integer_in("num_train_timesteps", 1, 100000, 1000));
  check(!c.has("trained_betas"), c.source(), ": trained_betas is not supported");
  check(!c.boolean("rescale_betas_zero_snr", false), c.source(), ": rescale_betas_zero_snr is not supported");
  check(!c.boolean("thresholding", false), c.source(), ": thresholding is not supported");
  const double b0 = c.number_in("beta_start", 1e-12, 0.999, 0.0001), b1 = c.number_in("beta_end", 1e-12, 0.999, 0.02);
  const std::string schedule = c.string("beta_schedule", "linear");
  std::vector<float> betas;
  if (schedule == "linear") {
    betas = linspace_f32(static_cast<float>(b0), static_cast<float>(b1), n);
  } else if (schedule == "scaled_linear") {
    betas = linspace_f32(static_cast<float>(std::sqrt(b0)), static_cast<float>(std::sqrt(b1)), n);
    for (float& b : betas) b = b * b;
  } else {
    fail(c.source(), ": beta_schedule '", schedule, "' is not supported (linear, scaled_linear)");
  }
  // torch.cumprod accumulates float32 in double on the CPU
  double acc = 1.0;
  for (float b : betas) {
    acc *= static_cast<double>(1.0f - b);
    s.alphas_cumprod_.push_back(static_cast<float>(acc));
  }
  s.final_alpha_cumprod_ = c.boolean("set_alpha_to_one", true) ? 1.0f : s.alphas_cumprod_[0];
  const std::string pred = c.string("prediction_type", "epsilon");
  if (pred == "epsilon") s.prediction_ = Prediction::epsilon;
  else if (pred == "v_prediction") s.prediction_ = Prediction::v;
  else if (pred == "sample") s.prediction_ = Prediction::sample;
  else fail(c.source(), ": prediction_type '", pred, "' is not supported");
  s.spacing_ = c.string("timestep_spacing", "leading");
  check(s.spacing_ == "leading" || s.spacing_ == "trailing" || s.spacing_ == "linspace", c.source(),
        ": timestep_spacing '", s.spacing_, "' is not supported");
  s.steps_offset_ = static_cast<int>(c.integer_in("steps_offset", 0, n - 1, 0));
  check(!c.boolean("clip_sample", false), c.source(), ": clip_sample is not supported");
  return s;
}

std::vector<int> DdimScheduler::timesteps(int steps) const {
  const int n = train_timesteps();
  check_parameter(steps >= 1 && steps <= n, "steps", "must be between 1 and ", n, ", not ", steps);
  std::vector<int> t(static_cast<size_t>(steps));
  if (spacing_ == "linspace") {
    for (int i = 0; i < steps; ++i) {
      double v = steps == 1 ? 0.0 : static_cast<double>(n - 1) * i / (steps - 1);
      t[static_cast<size_t>(steps - 1 - i)] = static_cast<int>(std::nearbyint(v));  // numpy rounds half to even
    }
  } else if (spacing_ == "leading") {
    const int ratio = n / steps;
    for (int i = 0; i < steps; ++i) t[static_cast<size_t>(steps - 1 - i)] = i * ratio + steps_offset_;
  } else {  // trailing
    const double ratio = static_cast<double>(n) / steps;
    for (int i = 0; i < steps; ++i) t[static_cast<size_t>(i)] = static_cast<int>(std::nearbyint(n - i * ratio)) - 1;
  }
  // (leading spacing with steps_offset 1 reaches n at steps = n; diffusers then indexes past its table)
  for (int v : t)
    check_parameter(v >= 0 && v < n, "steps", steps, ": this scheduler's ", spacing_, " spacing gives timestep ", v,
          ", outside [0, ", n, "); use fewer steps");
  return t;
}

void DdimScheduler::step(std::span<const float> model_output, int timestep, int steps, std::span<float> sample) const {
  check(model_output.size() == sample.size(), "ddim step: model output and sample sizes differ");
  const int prev = timestep - train_timesteps() / steps;
  const float a = alpha_cumprod(timestep);
  const float a_prev = prev >= 0 ? alpha_cumprod(prev) : final_alpha_cumprod_;
  const float b = 1.0f - a;
  const float sa = std::sqrt(a), sb = std::sqrt(b), sa_prev = std::sqrt(a_prev);
  const float dir = std::sqrt(1.0f - a_prev - 0.0f);  // eta = 0: std_dev_t = 0
  for (size_t i = 0; i < sample.size(); ++i) {
    const float x = sample[i], m = model_output[i];
    float x0, eps;
    switch (prediction_) {
      case Prediction::epsilon:
        x0 = (x - sb * m) / sa;
        eps = m;
        break;
      case Prediction::v:
        x0 = sa * x - sb * m;
        eps = sa * m + sb * x;
        break;
      case Prediction::sample:
      default:
        x0 = m;
        eps = (x - sa * x0) / sb;
        break;
    }
    sample[i] = sa_prev * x0 + dir * eps;
  }
}

}  // namespace diffcalib::diffusion
