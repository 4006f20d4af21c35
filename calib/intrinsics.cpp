#include "calib/intrinsics.h"

#include <cmath>

#include "engine/error.h"

namespace diffcalib::calib {

Intrinsics Intrinsics::rescaled(int64_t w, int64_t h) const {
  const double sx = static_cast<double>(w) / width, sy = static_cast<double>(h) / height;
  return {fx * sx, fy * sy, cx * sx, cy * sy, w, h};
}

double Intrinsics::fov_x_deg() const { return 2.0 * std::atan(width / (2.0 * fx)) * 180.0 / M_PI; }
double Intrinsics::fov_y_deg() const { return 2.0 * std::atan(height / (2.0 * fy)) * 180.0 / M_PI; }

HostTensor incident_map(const Intrinsics& k) {
  HostTensor m({k.height, k.width, 3});
  for (int64_t j = 0; j < k.height; ++j)
    for (int64_t i = 0; i < k.width; ++i) {
      double x = (i + 0.5 - k.cx) / k.fx, y = (j + 0.5 - k.cy) / k.fy, n = std::sqrt(x * x + y * y + 1.0);
      float* p = &m.data[static_cast<size_t>((j * k.width + i) * 3)];
      p[0] = static_cast<float>(x / n), p[1] = static_cast<float>(y / n), p[2] = static_cast<float>(1.0 / n);
    }
  return m;
}

std::string impossible_camera(const Intrinsics& k) {
  auto bad = [](double f) { return !std::isfinite(f) || f <= 0; };
  if (!bad(k.fx) && !bad(k.fy)) return "";
  return message("the solver found fx ", k.fx, " and fy ", k.fy, ": a focal length must be positive and finite");
}

std::vector<std::string> camera_warnings(const Intrinsics& k) {
  std::vector<std::string> out;
  const double w = static_cast<double>(k.width), h = static_cast<double>(k.height);
  if (k.width > 0 && k.height > 0 &&
      (k.cx < -0.5 * w || k.cx > 1.5 * w || k.cy < -0.5 * h || k.cy > 1.5 * h || !std::isfinite(k.cx) ||
       !std::isfinite(k.cy)))
    out.push_back(message("the principal point (", k.cx, ", ", k.cy, ") lies more than half the image beyond its edges (",
                          k.width, "x", k.height, ")"));
  return out;
}

}  // namespace diffcalib::calib
