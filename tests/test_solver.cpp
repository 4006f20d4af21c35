// The solvers on synthetic incident maps made from known intrinsics.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <random>

#include "calib/intrinsics.h"
#include "calib/solver.h"

using namespace diffcalib;
using namespace diffcalib::calib;

namespace {

double e_f(const Intrinsics& got, const Intrinsics& k) {
  return std::max(std::abs(got.fx - k.fx) / k.fx, std::abs(got.fy - k.fy) / k.fy);
}
double e_b(const Intrinsics& got, const Intrinsics& k) {
  return std::max(2 * std::abs(got.cx - k.cx) / k.width, 2 * std::abs(got.cy - k.cy) / k.height);
}

// Gaussian noise on every component, a fraction of pixels replaced by random forward rays.
HostTensor corrupt(HostTensor m, double sigma, double outliers, uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> n(0.0f, static_cast<float>(sigma));
  std::uniform_real_distribution<float> u(-1, 1), p(0, 1);
  for (size_t i = 0; i < m.data.size(); i += 3) {
    if (p(rng) < outliers) {
      float x = u(rng), y = u(rng), z = 0.2f + 0.8f * p(rng), l = std::sqrt(x * x + y * y + z * z);
      m.data[i] = x / l, m.data[i + 1] = y / l, m.data[i + 2] = z / l;
    } else {
      for (int c = 0; c < 3; ++c) m.data[i + c] += n(rng);
    }
  }
  return m;
}

TEST(IncidentMap, RaysAreUnitAndFollowThePinholeModel) {
  Intrinsics k{300, 340, 140.5, 100.25, 256, 192};
  HostTensor m = incident_map(k);
  const float* p = &m.data[(7 * 256 + 11) * 3];
  EXPECT_NEAR(p[0] * p[0] + p[1] * p[1] + p[2] * p[2], 1.0, 1e-6);
  EXPECT_NEAR(p[0] / p[2], (11.5 - 140.5) / 300, 1e-6);
  EXPECT_NEAR(p[1] / p[2], (7.5 - 100.25) / 340, 1e-6);
}

TEST(Solver4Dof, ExactMapGivesExactIntrinsics) {
  for (Intrinsics k : {Intrinsics{300, 340, 140, 90, 256, 192}, Intrinsics{700, 700, 384, 384, 768, 768},
                       Intrinsics{120, 150, 40, 35, 96, 64}}) {
    Solution s = solve_4dof(incident_map(k));
    EXPECT_LT(e_f(s.k, k), 1e-4);
    EXPECT_LT(e_b(s.k, k), 1e-4);
    EXPECT_GT(s.inlier_ratio_x, 0.999);
  }
}

struct Errors {
  double ours_f = 0, ref_f = 0, ours_b = 0, ref_b = 0;
};

// Mean errors of our solver and of the reference algorithm (RANSAC only) on the same
// corrupted maps and the same samples.
Errors compare_with_reference(bool quantized) {
  Errors e;
  int n = 0;
  for (Intrinsics k : {Intrinsics{300, 340, 140, 90, 256, 192}, Intrinsics{180, 160, 70, 60, 128, 128},
                       Intrinsics{500, 520, 180, 150, 320, 256}}) {
    for (uint32_t seed = 1; seed <= 4; ++seed) {
      HostTensor m = corrupt(incident_map(k), 0.01, 0.2, seed);
      if (quantized) m = quantize_8bit(m);
      SolverOptions ref;
      ref.refine = false;
      ref.seed = seed;
      SolverOptions ours = ref;
      ours.refine = true;
      ours.debias_8bit = quantized;
      Solution a = solve_4dof(m, ours), b = solve_4dof(m, ref);
      e.ours_f += e_f(a.k, k), e.ref_f += e_f(b.k, k), e.ours_b += e_b(a.k, k), e.ref_b += e_b(b.k, k);
      ++n;
    }
  }
  e.ours_f /= n, e.ref_f /= n, e.ours_b /= n, e.ref_b /= n;
  std::printf("%s: mean e_f refined %.5f vs reference %.5f; mean e_b refined %.5f vs reference %.5f\n",
              quantized ? "8-bit" : "float", e.ours_f, e.ref_f, e.ours_b, e.ref_b);
  return e;
}

}  // namespace

// Gaussian noise (sigma 0.01), 20 % outliers, 3 cameras x 4 seeds. Measured:
// float maps e_f 0.00058 vs 0.00262, e_b 0.00027 vs 0.00181; 8-bit maps (the
// reference's truncation, de-biased to bin centres) e_f 0.00069 vs 0.00607,
// e_b 0.00028 vs 0.01395.
TEST(Solver4Dof, RefinementBeatsTheReferenceAlgorithm) {
  Errors f = compare_with_reference(false);
  EXPECT_LT(f.ours_f, 0.5 * f.ref_f);
  EXPECT_LT(f.ours_b, 0.5 * f.ref_b);
  Errors q = compare_with_reference(true);
  EXPECT_LT(q.ours_f, 0.5 * q.ref_f);
  EXPECT_LT(q.ours_b, 0.5 * q.ref_b);
}

TEST(Solver1Dof, RecoversTheFocalWhenTheCentreAssumptionHolds) {
  // a 640x480 image resized to 256x256: aspect fy/fx = (256/480)/(256/640) = 4/3
  const double f_in = 500;
  Intrinsics k{f_in * 256 / 640, f_in * 256 / 480, 128, 128, 256, 256};
  HostTensor m = corrupt(incident_map(k), 0.005, 0.1, 3);
  SolverOptions o;
  o.aspect = (256.0 / 480) / (256.0 / 640);
  Solution s = solve_1dof(m, o);
  EXPECT_LT(e_f(s.k, k), 0.005) << s.k.fx << " vs " << k.fx;
  EXPECT_DOUBLE_EQ(s.k.cx, 128);
  EXPECT_NEAR(s.k.fy / s.k.fx, 4.0 / 3.0, 1e-12);
}

TEST(Solver, RescalingToTheInputFrame) {
  Intrinsics k{200, 220, 128, 120, 256, 256};
  Intrinsics r = k.rescaled(1024, 768);
  EXPECT_DOUBLE_EQ(r.fx, 800);
  EXPECT_DOUBLE_EQ(r.fy, 660);
  EXPECT_DOUBLE_EQ(r.cx, 512);
  EXPECT_DOUBLE_EQ(r.cy, 360);
  EXPECT_NEAR(r.fov_x_deg(), 2 * std::atan(1024 / 1600.0) * 180 / M_PI, 1e-12);
}

TEST(Solver, MapWithoutForwardRaysIsAnError) {
  HostTensor m({4, 4, 3}, 0.0f);
  EXPECT_ANY_THROW(solve_4dof(m));
}

TEST(Solver4Dof, SharedCameraPoolsMaps) {
  Intrinsics k{300, 340, 140, 90, 256, 192};
  std::vector<HostTensor> maps;
  double single = 0;
  for (uint32_t seed = 1; seed <= 4; ++seed) {
    maps.push_back(corrupt(incident_map(k), 0.03, 0.3, seed));
    single += e_f(solve_4dof(maps.back()).k, k) / 4;
  }
  Solution pooled = solve_4dof(maps);
  std::printf("heavy noise: mean single-map e_f %.5f, pooled over 4 maps %.5f\n", single, e_f(pooled.k, k));
  EXPECT_LT(e_f(pooled.k, k), single);
  EXPECT_ANY_THROW(solve_4dof(std::vector<HostTensor>{maps[0], incident_map(Intrinsics{100, 100, 32, 32, 64, 64})}));
}
