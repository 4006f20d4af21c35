#include "calib/solver.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>

#include "engine/util/random.h"
#include "engine/error.h"

namespace diffcalib::calib {

namespace {

// Pixel coordinate (u or v) against ray tangent (a or b) for one axis.
struct Samples {
  std::vector<double> coord, tangent;
};

using Rng = util::Xoshiro256;  // the project's seeded generator

void samples(const HostTensor& map, uint64_t seed, int64_t budget, Samples& x, Samples& y) {
  check(map.shape.size() == 3 && map.shape[2] == 3, "incident map must be [H, W, 3], not ", map.shape);
  const int64_t W = map.shape[1], n = map.shape[0] * W;
  Rng rng(seed);
  const int64_t count = std::min<int64_t>(budget, n);
  for (int64_t s = 0; s < count; ++s) {
    const int64_t p = count == n ? s : static_cast<int64_t>(rng.below(static_cast<uint64_t>(n)));
    const float* v = &map.data[static_cast<size_t>(p * 3)];
    if (!(v[2] > 1e-3f) || !std::isfinite(v[0]) || !std::isfinite(v[1])) continue;  // rays must point forward
    const double u = p % W + 0.5, w = p / W + 0.5;
    x.coord.push_back(u), x.tangent.push_back(v[0] / v[2]);
    y.coord.push_back(w), y.tangent.push_back(v[1] / v[2]);
  }
}

// The samples of every map (the sample budget split between them).
void pooled_samples(const std::vector<HostTensor>& maps, const SolverOptions& o, Samples& x, Samples& y) {
  check(!maps.empty(), "no incident map to solve");
  for (size_t i = 0; i < maps.size(); ++i) {
    check(maps[i].shape == maps[0].shape, "pooled incident maps differ in size: ", maps[i].shape, " vs ", maps[0].shape);
    samples(maps[i], o.seed + 1000003 * i, o.samples / static_cast<int64_t>(maps.size()), x, y);
  }
  check(x.coord.size() >= 2, "the incident map has no usable rays (z <= 0 everywhere)");
}

struct Line {
  double f = 0, c = 0;
  int inliers = 0;
};

int count_inliers(const Samples& s, double f, double c, double thr, std::vector<char>* mask = nullptr) {
  int n = 0;
  if (mask) mask->assign(s.coord.size(), 0);
  for (size_t i = 0; i < s.coord.size(); ++i)
    if (std::abs((s.coord[i] - c) / f - s.tangent[i]) < thr) {
      ++n;
      if (mask) (*mask)[i] = 1;
    }
  return n;
}

// RANSAC over two-point hypotheses (the reference's algorithm).
Line ransac_line_fit(const Samples& s, int64_t extent, const SolverOptions& o, uint64_t seed) {
  Rng rng(seed);
  Line best;
  const size_t n = s.coord.size();
  for (int h = 0; h < o.hypotheses; ++h) {
    size_t i = rng.below(n), j = rng.below(n);
    double da = s.tangent[j] - s.tangent[i];
    if (i == j || std::abs(da) < 1e-12) continue;
    double f = (s.coord[j] - s.coord[i]) / da, c = s.coord[i] - f * s.tangent[i];
    if (!(f * 2.0 / extent >= 1e-2)) continue;  // reject fx_n < 1e-2 (normalised to [-1, 1])
    int k = count_inliers(s, f, c, o.threshold);
    if (k > best.inliers) best = {f, c, k};
  }
  return best;
}

// Least squares of a = p u + q over the inliers (the residual itself), repeated
// with the new inlier set until it stops changing.
int refine_line(const Samples& s, Line& line, const SolverOptions& o) {
  std::vector<char> mask, previous;
  int iterations = 0;
  for (; iterations < 50; ++iterations) {
    count_inliers(s, line.f, line.c, o.threshold, &mask);
    if (mask == previous) break;
    Eigen::Matrix2d ata = Eigen::Matrix2d::Zero();
    Eigen::Vector2d atb = Eigen::Vector2d::Zero();
    for (size_t i = 0; i < mask.size(); ++i)
      if (mask[i]) {
        Eigen::Vector2d r(s.coord[i], 1.0);
        ata += r * r.transpose();
        atb += r * s.tangent[i];
      }
    if (std::abs(ata.determinant()) < 1e-12) break;
    Eigen::Vector2d pq = ata.ldlt().solve(atb);
    if (!(std::abs(pq[0]) > 1e-12)) break;
    line.f = 1.0 / pq[0];
    line.c = -pq[1] / pq[0];
    previous = mask;
  }
  line.inliers = count_inliers(s, line.f, line.c, o.threshold);
  return iterations;
}

}  // namespace

HostTensor quantize_8bit(const HostTensor& map) {
  HostTensor q = map;
  for (float& v : q.data) {
    float k = std::floor(std::clamp((v + 1.0f) / 2.0f * 255.0f, 0.0f, 255.0f));  // uint8() truncates
    v = k / 255.0f * 2.0f - 1.0f;
  }
  return q;
}

namespace {
HostTensor prepared(const HostTensor& input, const SolverOptions& o) {
  HostTensor map = o.quantize_8bit ? quantize_8bit(input) : input;
  if (o.debias_8bit)
    for (float& v : map.data) v += 1.0f / 255.0f;
  return map;
}
}  // namespace

Solution solve_4dof(const HostTensor& map, const SolverOptions& o) { return solve_4dof(std::vector<HostTensor>{map}, o); }
Solution solve_1dof(const HostTensor& map, const SolverOptions& o) { return solve_1dof(std::vector<HostTensor>{map}, o); }

namespace {
// The (u, a) and (v, b) samples of every map after the options' preparation; the maps' size.
struct Pooled {
  Samples x, y;
  int64_t H = 0, W = 0;
};
Pooled pool(const std::vector<HostTensor>& inputs, const SolverOptions& o) {
  check(!inputs.empty(), "no incident map to solve");
  std::vector<HostTensor> maps;
  for (const auto& m : inputs) maps.push_back(prepared(m, o));
  Pooled p;
  pooled_samples(maps, o, p.x, p.y);
  p.H = maps[0].shape[0], p.W = maps[0].shape[1];
  return p;
}
}  // namespace

Solution solve_4dof(const std::vector<HostTensor>& inputs, const SolverOptions& o) {
  Pooled p = pool(inputs, o);
  const Samples &x = p.x, &y = p.y;
  const int64_t H = p.H, W = p.W;
  Line lx = ransac_line_fit(x, W, o, o.seed + 1), ly = ransac_line_fit(y, H, o, o.seed + 2);
  check(lx.inliers > 0 && ly.inliers > 0, "the solver found no camera consistent with the incident map");
  Solution s;
  if (o.refine) s.refinement_iterations = std::max(refine_line(x, lx, o), refine_line(y, ly, o));
  s.k = {lx.f, ly.f, lx.c, ly.c, W, H};
  s.inlier_ratio_x = static_cast<double>(lx.inliers) / x.coord.size();
  s.inlier_ratio_y = static_cast<double>(ly.inliers) / y.coord.size();
  return s;
}

Solution solve_1dof(const std::vector<HostTensor>& inputs, const SolverOptions& o) {
  Pooled p = pool(inputs, o);
  const Samples &x = p.x, &y = p.y;
  const int64_t H = p.H, W = p.W;
  const double cx = W / 2.0, cy = H / 2.0;
  // the reference's search: f in linspace(100, 4096, 2048) px at the processing size
  double best_f = 0;
  int best = -1;
  for (int i = 0; i < 2048; ++i) {
    double f = 100.0 + (4096.0 - 100.0) * i / 2047.0;
    int k = count_inliers(x, f, cx, o.threshold) + count_inliers(y, f * o.aspect, cy, o.threshold);
    if (k > best) best = k, best_f = f;
  }
  Solution s;
  double f = best_f;
  if (o.refine) {
    // least squares for g = 1/f over both axes' inliers, until the inliers settle
    std::vector<char> mx, my, px, py;
    for (int it = 0; it < 50; ++it, ++s.refinement_iterations) {
      count_inliers(x, f, cx, o.threshold, &mx);
      count_inliers(y, f * o.aspect, cy, o.threshold, &my);
      if (mx == px && my == py) break;
      double num = 0, den = 0;
      for (size_t i = 0; i < mx.size(); ++i)
        if (mx[i]) num += (x.coord[i] - cx) * x.tangent[i], den += (x.coord[i] - cx) * (x.coord[i] - cx);
      for (size_t i = 0; i < my.size(); ++i)
        if (my[i]) {
          double d = (y.coord[i] - cy) / o.aspect;
          num += d * y.tangent[i], den += d * d;
        }
      if (!(num > 0 && den > 0)) break;
      f = den / num;
      px = mx, py = my;
    }
  }
  s.k = {f, f * o.aspect, cx, cy, W, H};
  s.inlier_ratio_x = static_cast<double>(count_inliers(x, f, cx, o.threshold)) / x.coord.size();
  s.inlier_ratio_y = static_cast<double>(count_inliers(y, f * o.aspect, cy, o.threshold)) / y.coord.size();
  return s;
}

}  // namespace diffcalib::calib
