// `diffcalib info --check`: every kernel family the models use, run on the
// selected device in fp32 and fp16 storage and compared with its CPU reference
// (ops::ref, double accumulation). A driver or GPU the tests never ran on shows
// here whether the engine computes right before any timing or result is trusted.
// Tolerances are the op tests' (tests/test_ops.cpp): max |err| <= atol + rtol * max |ref|.
#include "apps/device_check.h"

#include <cstdio>
#include <exception>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <string_view>
#include <vector>

#include "engine/graph/executor.h"
#include "engine/graph/graph.h"
#include "engine/ops/ops.h"

namespace diffcalib::app {

namespace {

struct Tol {
  double rtol, atol;
};

// One case: a graph of one op over random inputs, on the device and on the CPU.
class Case {
 public:
  // the graph picks the kernels the pipeline would on this device (Winograd on CPU devices)
  Case(DType dt, const KernelOptions& kernels) : dt_(dt), g_(dt) { g_.set_kernels(kernels); }
  Value in(const std::string& name, const Shape& s, float lo = -1.0f, float hi = 1.0f) {
    host_[name] = stored(random(s, lo, hi));
    feed_.push_back(name);
    return g_.input(name, s, dt_);
  }
  Value param(const std::string& name, const Shape& s) {
    host_[name] = stored(random(s, -1.0f, 1.0f));
    return g_.param(name, host_[name], dt_);
  }
  const HostTensor& host(const std::string& name) const { return host_.at(name); }
  // max |err| and the tolerance it is held to
  std::pair<double, double> run(Runtime& rt, Value out, const HostTensor& want, Tol tol) {
    g_.mark_output(out, "out");
    Executor ex(rt, g_);
    for (const auto& name : feed_) ex.set_input(name, host_.at(name).data);
    ex.run();
    const Diff d = compare(ex.read("out"), want);
    return {d.max_abs, tol.atol + tol.rtol * d.max_ref};
  }

 private:
  HostTensor random(const Shape& s, float lo, float hi) {
    std::uniform_real_distribution<float> u(lo, hi);
    HostTensor t(s);
    for (float& v : t.data) v = u(rng_);
    return t;
  }
  // what the device holds: the reference sees fp16 inputs rounded alike
  HostTensor stored(HostTensor t) const {
    if (dt_ == DType::f16)
      for (float& v : t.data) v = round_to_half(v);
    return t;
  }
  DType dt_;
  Graph g_;
  std::map<std::string, HostTensor> host_;
  std::vector<std::string> feed_;
  std::mt19937 rng_{20261216};
};

struct Check {
  const char* name;
  Tol fp32, fp16;
  std::function<std::pair<Value, HostTensor>(Case&)> build;  // the device value and its reference
};

// a convolution of x [B, Ci, H, W] to co channels, kernel k, stride, "same" padding, with bias;
// fp32_rtol 3e-5 where CPU devices take F(4x4, 3x3) Winograd (its transforms cost precision)
Check conv_check(const char* name, Shape x, int64_t co, int k, int stride, double fp32_rtol = 2e-6) {
  return {name, {fp32_rtol, 1e-6}, {2e-3, 1e-5}, [=](Case& c) {
            const auto p = ops::Conv2dParams::same(k, stride);
            Value y = ops::conv2d(c.in("x", x), c.param("w", {co, x[1], k, k}), c.param("b", {co}), p);
            return std::pair{y, ops::ref::conv2d(c.host("x"), c.host("w"), &c.host("b"), p)};
          }};
}

std::vector<Check> checks() {
  return {
      {"linear 129x40 -> 200, bias + residual", {2e-6, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::linear(c.in("x", {129, 40}), c.param("w", {200, 40}), c.param("b", {200}), c.in("r", {129, 200}));
         return std::pair{y, ops::ref::linear(c.host("x"), c.host("w"), &c.host("b"), &c.host("r"))};
       }},
      {"linear 3x37x130 -> 19 (ragged)", {2e-6, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::linear(c.in("x", {3, 37, 130}), c.param("w", {19, 130}), c.param("b", {19}));
         return std::pair{y, ops::ref::linear(c.host("x"), c.host("w"), &c.host("b"), nullptr)};
       }},
      {"linear 9x1600 -> 24 (K slices)", {2e-6, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::linear(c.in("x", {9, 1600}), c.param("w", {24, 1600}));
         return std::pair{y, ops::ref::linear(c.host("x"), c.host("w"), nullptr, nullptr)};
       }},
      {"matmul 3 x 33x20x48", {2e-6, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::matmul(c.in("a", {3, 33, 48}), c.in("b", {3, 48, 20}), 0.5f);
         return std::pair{y, ops::ref::matmul(c.host("a"), c.host("b"), 0.5f)};
       }},
      conv_check("conv 3x3 2x16x13x11 -> 24", {2, 16, 13, 11}, 24, 3, 1),
      conv_check("conv 3x3 1x64x8x8 -> 64 (vec4 tiles)", {1, 64, 8, 8}, 64, 3, 1),
      conv_check("conv 3x3 stride 2 2x8x12x10 -> 16", {2, 8, 12, 10}, 16, 3, 2),
      conv_check("conv 1x1 2x32x7x9 -> 20", {2, 32, 7, 9}, 20, 1, 1),
      conv_check("conv 3x3 1x128x32x32 -> 128 (Winograd on CPU devices)", {1, 128, 32, 32}, 128, 3, 1, 3e-5),
      {"group norm + SiLU 2x32x9x7, 8 groups", {1e-5, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::group_norm(c.in("x", {2, 32, 9, 7}), 8, c.param("g", {32}), c.param("b", {32}), 1e-5f, true);
         return std::pair{y, ops::ref::group_norm(c.host("x"), 8, c.host("g"), c.host("b"), 1e-5f, true)};
       }},
      {"layer norm 2x77x64", {1e-5, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::layer_norm(c.in("x", {2, 77, 64}), c.param("g", {64}), c.param("b", {64}), 1e-5f);
         return std::pair{y, ops::ref::layer_norm(c.host("x"), c.host("g"), c.host("b"), 1e-5f)};
       }},
      {"attention 2x100 over 77 tokens, 2 heads of 32", {1e-5, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::attention(c.in("q", {2, 100, 64}), c.in("k", {2, 77, 64}), c.in("v", {2, 77, 64}), 2);
         return std::pair{y, ops::ref::attention(c.host("q"), c.host("k"), c.host("v"), 2)};
       }},
      {"GEGLU 3x77x128", {1e-6, 1e-6}, {1e-3, 1e-6},
       [](Case& c) {
         Value y = ops::geglu(c.in("x", {3, 77, 128}, -4.0f, 4.0f));
         return std::pair{y, ops::ref::geglu(c.host("x"))};
       }},
      {"linear + GEGLU 2x20x128 -> 2x20x512 (fused epilogue)", {2e-6, 1e-6}, {2e-3, 1e-5},
       [](Case& c) {
         Value y = ops::linear_geglu(c.in("x", {2, 20, 128}), c.param("w", {1024, 128}), c.param("b", {1024}));
         return std::pair{y, ops::ref::geglu(ops::ref::linear(c.host("x"), c.host("w"), &c.host("b"), nullptr))};
       }},
      {"upsample x2 and concat 2x12x5x7", {1e-7, 1e-7}, {1e-3, 1e-7},
       [](Case& c) {
         Value a = c.in("a", {2, 12, 5, 7}), b = c.in("b", {2, 4, 10, 14});
         Value y = ops::concat({ops::upsample_nearest(a, 10, 14), b}, 1);
         const HostTensor up = ops::ref::upsample_nearest(c.host("a"), 10, 14);
         return std::pair{y, ops::ref::concat({&up, &c.host("b")}, 1)};
       }},
  };
}

// The checks of products, which the cooperative-matrix family computes from fp16
// operands whatever the storage: held to the fp16 tolerances there.
bool on_matrix_units(const Check& c) {
  const std::string_view name(c.name);
  for (const char* op : {"linear", "matmul", "conv", "attention"})
    if (name.starts_with(op)) return true;
  return false;
}

}  // namespace

int check_device(Runtime& rt) {
  int failed = 0, total = 0;
  for (const Check& check : checks()) {
    for (DType dt : {DType::f32, DType::f16}) {
      const char* precision = dt == DType::f16 ? "fp16" : "fp32";
      ++total;
      try {  // a kernel the driver cannot build or run fails its check, and the others still run
        Case c(dt, rt.context().kernels());
        auto [value, want] = check.build(c);
        const bool fp16_operands = dt == DType::f16 || (rt.context().kernels().coopmat && on_matrix_units(check));
        const auto [err, tol] = c.run(rt, value, want, fp16_operands ? check.fp16 : check.fp32);
        // with the validation layer on (DIFFCALIB_VALIDATION=1), a message fails the check
        const std::vector<std::string> messages = rt.context().take_validation_messages();
        const bool ok = err <= tol && messages.empty();
        failed += ok ? 0 : 1;
        std::printf("  %-50s %s  max error %.2e (tolerance %.2e)  %s\n", check.name, precision, err, tol,
                    !messages.empty() ? "VALIDATION" : ok ? "ok" : "DIFFERS");
        for (const std::string& m : messages) std::printf("    validation: %s\n", m.c_str());
      } catch (const std::exception& e) {
        ++failed;
        std::printf("  %-50s %s  FAILED: %s\n", check.name, precision, e.what());
      }
    }
  }
  std::printf("%d of %d kernel checks match the CPU reference\n", total - failed, total);
  return failed;
}

}  // namespace diffcalib::app
