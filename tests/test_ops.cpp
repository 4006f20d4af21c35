// Every op on the Vulkan device against its CPU reference (double accumulation),
// over odd shapes, shapes that are not multiples of the tiles, batch > 1, fp32 and
// fp16 storage. Tolerances: max |err| <= atol + rtol * max |ref|, stated per op.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <cstdlib>
#include <random>
#include <set>

#include "engine/error.h"
#include "engine/io/npy.h"
#include "engine/ops/ops.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;

namespace {

struct Tol {
  double rtol, atol;
};

// The kernel family a case runs: the device's own (lavapipe: the CPU variants), the
// GPU variants (on any device), or the cooperative-matrix ones (where the device has
// matrix units, else skipped: coopmat_runtime).
enum class Family { device, gpu, coopmat };

// Parameters: storage dtype, and the kernel family.
class OpTest : public VulkanTest, public ::testing::WithParamInterface<std::tuple<DType, Family>> {
 protected:
  void SetUp() override {
    if (coopmat()) SKIP_WITHOUT_COOPMAT();
  }
  DType dt() const { return std::get<0>(GetParam()); }
  bool f16() const { return dt() == DType::f16; }
  bool coopmat() const { return std::get<1>(GetParam()) == Family::coopmat; }
  Runtime& rt() const {
    switch (std::get<1>(GetParam())) {
      case Family::gpu: return gpu_kernel_runtime();
      case Family::coopmat: return *coopmat_runtime();
      default: return runtime();
    }
  }
  Tol tol(Tol fp32, Tol fp16) const { return f16() ? fp16 : fp32; }
  // The same for ops on matrix units, whose operands the coopmat family rounds to fp16.
  Tol mtol(Tol fp32, Tol fp16) const { return f16() || coopmat() ? fp16 : fp32; }

  // A fresh graph per case; inputs are stored in the test dtype and the reference sees
  // them rounded alike. The graph takes the forms of its family's device (GPU forms
  // for the device and GPU families, as before; a case may pick CPU forms).
  void reset() {
    g_ = std::make_unique<Graph>(dt());
    if (coopmat()) g_->set_kernels(rt().context().kernels());
    inputs_.clear();
  }
  Value in(const std::string& name, const HostTensor& t) {
    inputs_[name] = f16() ? rounded_to_half(t) : t;
    return g_->input(name, t.shape, dt());
  }
  Value param(const std::string& name, const HostTensor& t) {
    inputs_["param:" + name] = f16() ? rounded_to_half(t) : t;
    return g_->param(name, t, dt());
  }
  const HostTensor& host(const std::string& name) {
    auto it = inputs_.find(name);
    return it != inputs_.end() ? it->second : inputs_.at("param:" + name);
  }
  HostTensor run_one(Value out) {
    g_->mark_output(out, "out");
    std::map<std::string, HostTensor> feed;
    for (auto& [k, v] : inputs_)
      if (k.rfind("param:", 0) != 0) feed[k] = v;
    return run(rt(), *g_, feed, {"out"}).at("out");
  }

  std::unique_ptr<Graph> g_;
  std::map<std::string, HostTensor> inputs_;
  std::mt19937 rng{1234};
};

std::string case_name(const ::testing::TestParamInfo<std::tuple<DType, Family>>& info) {
  const Family f = std::get<1>(info.param);
  return std::string(dtype_name(std::get<0>(info.param))) +
         (f == Family::gpu ? "_gpu_kernels" : f == Family::coopmat ? "_coopmat_kernels" : "_device_kernels");
}

}  // namespace

TEST_P(OpTest, BinaryBroadcasts) {
  const std::vector<std::pair<Shape, Shape>> cases = {
      {{7}, {7}}, {{3, 5, 7}, {7}}, {{2, 3, 5, 7}, {2, 3, 1, 1}}, {{2, 1, 5}, {1, 4, 1}}, {{2, 320, 3, 5}, {2, 320, 1, 1}},
      // rows of whole texels with one value a row, either side (the vec4 kernel); the
      // last's grid stride wraps rows
      {{2, 320, 4, 6}, {2, 320, 1, 1}}, {{2, 7, 1, 1}, {2, 7, 4, 4}}, {{2, 512, 4, 5}, {2, 512, 1, 1}}};
  for (auto op : {ops::BinaryOp::add, ops::BinaryOp::mul, ops::BinaryOp::sub})
    for (const auto& [sa, sb] : cases) {
      reset();
      Value y = ops::binary(op, in("a", random_tensor(sa, rng)), in("b", random_tensor(sb, rng)), 0.5f);
      HostTensor got = run_one(y);
      Tol t = tol({1e-7, 1e-7}, {1e-3, 1e-7});
      expect_close(got, ops::ref::binary(op, host("a"), host("b"), 0.5f), t.rtol, t.atol,
                   "binary " + to_string(sa) + " " + to_string(sb));
    }
}

TEST_P(OpTest, UnaryAndGeglu) {
  // {3, 700, 12} and {2, 20000}: the vec4 GEGLU's grid stride wraps rows (stride % D != 0)
  // and spans less than one row
  for (Shape s : {Shape{1}, Shape{3, 77}, Shape{2, 5, 9, 13}, Shape{3, 700, 12}, Shape{2, 20000}}) {
    for (auto op : {ops::UnaryOp::scale, ops::UnaryOp::silu, ops::UnaryOp::gelu}) {
      reset();
      HostTensor x = random_tensor(s, rng, -6.0f, 6.0f);
      HostTensor got = run_one(ops::unary(op, in("x", x), 0.25f));
      // GELU uses an erf approximation good to ~1.2e-7 relative.
      Tol t = tol({1e-6, 1e-6}, {1e-3, 1e-6});
      expect_close(got, ops::ref::unary(op, host("x"), 0.25f), t.rtol, t.atol, "unary " + to_string(s));
    }
    reset();
    Shape gs = s;
    gs.back() *= 2;
    HostTensor got = run_one(ops::geglu(in("x", random_tensor(gs, rng, -4, 4))));
    Tol t = tol({1e-6, 1e-6}, {1e-3, 1e-6});
    expect_close(got, ops::ref::geglu(host("x")), t.rtol, t.atol, "geglu " + to_string(gs));
  }
}

TEST_P(OpTest, LinearWithBiasAndResidual) {
  struct C {
    Shape x;
    int64_t n;
  };
  // (129, 40) -> 200 and (3, 37, 64) -> 36 take the vec4 kernel (K, N multiples of 4), with ragged M;
  // (9, 1600) -> 24 also splits K into slices (CPU devices, fp32): bias and residual once.
  // N and K of 320 or more, the vec4 kernel's blocks of 32 rows x 16 columns (fp32
  // operands; in fp16 where K is not a multiple of 8): (40, 324) -> 332 with ragged rows
  // and columns, and (2, 20, 1600) -> 332 in 3 slices of K
  for (const C& c : {C{{1, 1}, 1}, C{{5, 3}, 7}, C{{2, 77, 64}, 65}, C{{3, 37, 130}, 19}, C{{129, 40}, 200}, C{{3, 37, 64}, 36},
                     C{{9, 1600}, 24}, C{{40, 324}, 332}, C{{2, 20, 1600}, 332}}) {
    reset();
    HostTensor w = random_tensor({c.n, c.x.back()}, rng), b = random_tensor({c.n}, rng);
    Shape ys = c.x;
    ys.back() = c.n;
    Value y = ops::linear(in("x", random_tensor(c.x, rng)), param("w", w), param("b", b), in("r", random_tensor(ys, rng)));
    HostTensor got = run_one(y);
    HostTensor want = ops::ref::linear(host("x"), host("w"), &host("b"), &host("r"));
    Tol t = mtol({2e-6, 1e-6}, {2e-3, 1e-5});
    expect_close(got, want, t.rtol, t.atol, "linear " + to_string(c.x) + " -> " + std::to_string(c.n));
  }
}

TEST_P(OpTest, LinearGegluMatchesGegluOfLinear) {
  struct C {
    Shape x;
    int64_t n;  // output features (the weight has 2n rows)
    bool bias;
  };
  // (3, 37, 64) -> 36 and (2, 20, 128) -> 512: the vec4 kernel (packed fp16 too), 16-row
  // and ragged M, vec4 stores; (5, 40) -> 6: vec4 reads, scalar stores (N % 4 != 0);
  // (2, 9, 30) -> 11: the generic kernel (K % 4 != 0); (4, 1600) -> 8: K longer than a
  // slice (not sliced: the epilogue needs the whole sums); (2, 20, 324) -> 328: N and K
  // of 320 or more, blocks of 32 rows x 8 columns of h and g, ragged columns
  for (const C& c : {C{{3, 37, 64}, 36, true}, C{{2, 20, 128}, 512, true}, C{{5, 40}, 6, true},
                     C{{2, 9, 30}, 11, true}, C{{2, 9, 32}, 12, false}, C{{4, 1600}, 8, true}, C{{1, 1}, 1, true},
                     C{{2, 20, 324}, 328, true}}) {
    reset();
    HostTensor w = random_tensor({2 * c.n, c.x.back()}, rng), b = random_tensor({2 * c.n}, rng);
    Value y = ops::linear_geglu(in("x", random_tensor(c.x, rng)), param("w", w), c.bias ? param("b", b) : Value{});
    ASSERT_EQ(g_->nodes().back().op->name(), "linear_geglu");
    HostTensor got = run_one(y);
    HostTensor want = ops::ref::geglu(ops::ref::linear(host("x"), host("w"), c.bias ? &host("b") : nullptr, nullptr));
    Shape ys = c.x;
    ys.back() = c.n;
    ASSERT_EQ(got.shape, ys);
    Tol t = mtol({2e-6, 1e-6}, {2e-3, 1e-5});
    expect_close(got, want, t.rtol, t.atol, "linear_geglu " + to_string(c.x) + " -> " + std::to_string(c.n));
  }
}

TEST_P(OpTest, LinearOverChannelsBothWays) {
  for (Shape s : {Shape{1, 8, 3, 5}, Shape{2, 33, 7, 6}, Shape{2, 16, 4, 6}}) {  // the last takes the vec4 GEMM
    reset();
    const int64_t N = 19;
    HostTensor w = random_tensor({N, s[1]}, rng), b = random_tensor({N}, rng);
    Value tokens = ops::linear_from_channels(in("x", random_tensor(s, rng)), param("w", w), param("b", b));
    HostTensor got = run_one(tokens);
    HostTensor want = ops::ref::linear(ops::ref::channels_to_tokens(host("x")), host("w"), &host("b"), nullptr);
    Tol t = mtol({2e-6, 1e-6}, {2e-3, 1e-5});
    expect_close(got, want, t.rtol, t.atol, "linear_from_channels " + to_string(s));

    reset();
    HostTensor w2 = random_tensor({s[1], N}, rng), b2 = random_tensor({s[1]}, rng);
    Value back = ops::linear_to_channels(in("t", random_tensor({s[0], s[2] * s[3], N}, rng)), param("w2", w2),
                                         param("b2", b2), in("r", random_tensor(s, rng)), s[2], s[3]);
    got = run_one(back);
    HostTensor lin = ops::ref::linear(host("t"), host("w2"), &host("b2"), nullptr);
    want = ops::ref::binary(ops::BinaryOp::add, host("r"), ops::ref::tokens_to_channels(lin, s[2], s[3]));
    expect_close(got, want, t.rtol, t.atol, "linear_to_channels " + to_string(s));
  }
}

TEST_P(OpTest, BatchedMatmul) {
  // {2, 20, 1700, 12}: K in 3 slices on CPU devices (fp32), each adding to C; {2, 40,
  // 324, 332}: N and K of 320 or more, B along N in blocks of 32 rows x 16 columns, ragged
  for (auto [B, M, K, N] : std::vector<std::array<int64_t, 4>>{
           {1, 1, 1, 1}, {3, 17, 9, 33}, {2, 64, 64, 64}, {1, 65, 127, 3}, {2, 20, 1700, 12}, {2, 40, 324, 332}}) {
    reset();
    HostTensor got = run_one(ops::matmul(in("a", random_tensor({B, M, K}, rng)), in("b", random_tensor({B, K, N}, rng)), 0.5f));
    Tol t = mtol({2e-6, 1e-6}, {2e-3, 1e-5});
    expect_close(got, ops::ref::matmul(host("a"), host("b"), 0.5f), t.rtol, t.atol, "matmul");
  }
}

TEST_P(OpTest, Conv2dAnyKernelStridePadding) {
  struct C {
    Shape x;
    int64_t co, k;
    ops::Conv2dParams p;
    bool bias, residual;
  };
  const std::vector<C> cases = {
      {{1, 3, 8, 8}, 5, 3, {1, 1, 1, 1}, true, false},    // 3x3 same
      {{2, 7, 9, 11}, 13, 3, {2, 2, 1, 1}, true, false},  // 3x3 stride 2, odd sizes (VAE/U-Net downsample)
      {{2, 6, 5, 7}, 9, 1, {1, 1, 0, 0}, true, true},     // 1x1 -> GEMM path, with residual
      {{2, 8, 4, 5}, 12, 1, {1, 1, 0, 0}, true, true},    // 1x1 -> vec4 GEMM
      {{1, 4, 6, 5}, 3, 1, {2, 2, 0, 0}, false, false},   // 1x1 stride 2 (conv kernel)
      {{1, 2, 7, 6}, 4, 5, {1, 2, 2, 1}, true, true},     // 5x5, asymmetric stride and padding
      {{3, 12, 6, 6}, 33, 3, {1, 1, 1, 1}, true, true},   // batch 3, 12 input channels like DiffCalib's conv_in
      {{1, 3, 4, 4}, 2, 2, {1, 1, 0, 0}, true, false},    // even kernel, no padding
      {{2, 5, 9, 8}, 6, 3, {2, 2, 0, 0, 1, 1}, true, false},  // the VAE encoder's (0, 1, 0, 1) pad, stride 2
      {{2, 6, 5, 16}, 8, 3, {1, 1, 1, 1}, true, true},    // vec4 3x3 kernel: rows of 8-pixel tiles, residual
      {{1, 12, 3, 8}, 16, 3, {1, 1, 1, 1}, false, false}, // vec4 3x3 kernel, no bias, 3 rows (top/bottom padding)
      {{3, 4, 8, 24}, 24, 3, {1, 1, 1, 1}, true, false},  // vec4 3x3 kernel, batch 3, left/right tiles
      {{2, 5, 4, 4}, 8, 3, {1, 1, 1, 1}, true, true},     // vec4 3x3 kernel with 4-pixel tiles (the 4x4 level)
      {{1, 3, 5, 12}, 16, 3, {1, 1, 1, 1}, true, false},  // 4-pixel tiles, 3 per row
      {{1, 16, 128, 128}, 16, 3, {1, 1, 1, 1}, true, true},  // the shipped VAE's 128x128 level
      {{1, 3, 128, 128}, 16, 3, {1, 1, 1, 1}, true, false},  // its conv_in
      {{1, 16, 128, 128}, 16, 3, {2, 2, 0, 0, 1, 1}, true, false},  // its first downsample
      {{3, 300, 4, 8}, 16, 3, {1, 1, 1, 1}, true, true},   // vec4 3x3 over 3 channel slices (CPU devices, fp32)
      {{1, 260, 4, 20}, 48, 3, {1, 1, 1, 1}, true, false}, // 3 slices x 3 weight blocks of 16 channels
      {{2, 130, 8, 8}, 24, 3, {1, 1, 1, 1}, true, true},   // 2 slices x 3 weight blocks of 8 channels
      {{1, 260, 4, 4}, 48, 3, {1, 1, 1, 1}, true, true},   // 16 pixels: all channels at once
      {{1, 5, 10, 32}, 16, 3, {1, 1, 1, 1}, true, true},   // 4-row tiles, the last one half outside the image
      {{2, 3, 9, 36}, 8, 3, {1, 1, 1, 1}, false, false},  // 4-row tiles of 4 pixels, batch 2
      {{1, 160, 8, 32}, 8, 3, {1, 1, 1, 1}, true, true},   // 4-row tiles over 2 channel slices
      {{8, 6, 4, 4}, 8, 3, {1, 1, 1, 1}, true, true},      // 4-row tiles from 8 samples of the 4x4 level
      {{5, 4, 6, 8}, 16, 3, {1, 1, 1, 1}, true, false},    // 4-row tiles over samples, half outside
      {{2, 6, 16, 16}, 8, 3, {2, 2, 1, 1}, true, true},    // vec4 3x3 stride 2 (U-Net downsample), 8-pixel tiles
      {{1, 5, 8, 24}, 16, 3, {2, 2, 1, 1}, false, false},  // stride 2, 4-pixel tiles (12 output columns)
      {{1, 3, 40, 64}, 8, 3, {2, 2, 1, 1}, true, false},   // stride 2, 4-row tiles
      {{1, 4, 34, 32}, 8, 3, {2, 2, 0, 0, 1, 1}, true, true},  // the VAE's pad, 4-row tiles, the last one partial
      {{1, 140, 16, 24}, 16, 3, {2, 2, 1, 1}, true, false}, // stride 2 over 2 channel slices
      {{1, 20, 4, 4}, 32, 3, {1, 1, 1, 1}, true, true},    // single rows of 16 channels (the 4x4 level)
      {{1, 140, 8, 16}, 48, 3, {1, 1, 1, 1}, false, true}, // single rows of 16 channels, 2 channel slices
      // output channels padded to eights (never stored): the shipped VAE's conv_out,
      // 12 as 16 in single rows (the 4x4 level), 20 as 24 over 2 channel slices, 6 with
      // the VAE's stride-2 pad
      {{1, 16, 128, 128}, 3, 3, {1, 1, 1, 1}, true, false},
      {{2, 20, 4, 4}, 12, 3, {1, 1, 1, 1}, true, true},
      {{1, 140, 8, 16}, 20, 3, {1, 1, 1, 1}, true, true},
      {{1, 4, 16, 16}, 6, 3, {2, 2, 0, 0, 1, 1}, true, false},
      // outputs 4, 8 or 12 wide on CPU devices (conv3x3_small; the cases above of 4x4 and 8x8
      // outputs take it there too). Light weights (up to 2^19), tiles of 16 pixels: 2 rows
      // of 8, 4 rows of 4 (5 rows: 1 row a tile), 1 of 8 (7 rows), 2 of 8 over 2
      // workgroups of lanes (72 channels), stride 2 with either padding, 24 channels (3
      // lanes of 8)
      {{1, 6, 12, 8}, 8, 3, {1, 1, 1, 1}, true, true},
      {{2, 9, 8, 4}, 16, 3, {1, 1, 1, 1}, true, false},
      {{3, 9, 5, 4}, 16, 3, {1, 1, 1, 1}, false, true},
      {{1, 3, 7, 8}, 8, 3, {1, 1, 1, 1}, true, false},
      {{2, 70, 4, 8}, 72, 3, {1, 1, 1, 1}, true, true},
      {{1, 4, 8, 8}, 16, 3, {2, 2, 1, 1}, true, true},
      {{2, 20, 16, 16}, 24, 3, {2, 2, 0, 0, 1, 1}, false, true},
      {{2, 5, 6, 12}, 8, 3, {1, 1, 1, 1}, true, true},       // 12 wide: tiles of 1 row
      {{1, 4, 24, 24}, 8, 3, {2, 2, 1, 1}, true, true},      // stride 2 to 12 wide
      // heavier weights, tiles of 32 pixels: 4 rows of 8 (each channel's sums over 2
      // input channels a step), stride 2; 5 rows of 4; 12 wide: 2 rows, 1 row (3 rows)
      {{1, 256, 12, 8}, 264, 3, {1, 1, 1, 1}, true, true},
      {{1, 232, 16, 16}, 264, 3, {2, 2, 0, 0, 1, 1}, false, true},
      {{1, 243, 5, 4}, 240, 3, {1, 1, 1, 1}, true, false},
      {{1, 240, 6, 12}, 248, 3, {1, 1, 1, 1}, true, true},
      {{1, 240, 3, 12}, 248, 3, {1, 1, 1, 1}, true, false},
  };
  // Matrix units take every convolution as one implicit GEMM, so most of the cases
  // above (tilings of the CPU-device kernels) are one case there: they run the ones
  // that differ in kernel, stride, padding, batch, and K or output channels past one tile.
  const std::set<size_t> matrix_unit_cases = {0, 1, 2, 4, 5, 6, 7, 8, 17, 28, 41, 46, 47};
  for (size_t ci = 0; ci < cases.size(); ++ci) {
    if (coopmat() && !matrix_unit_cases.count(ci)) continue;
    const C& c = cases[ci];
    reset();
    HostTensor w = random_tensor({c.co, c.x[1], c.k, c.k}, rng), b = random_tensor({c.co}, rng);
    Value x = in("x", random_tensor(c.x, rng));
    Value bias = c.bias ? param("b", b) : Value{};
    Shape ys{c.x[0], c.co, (c.x[2] + c.p.pad_h + c.p.bottom() - c.k) / c.p.stride_h + 1,
             (c.x[3] + c.p.pad_w + c.p.right() - c.k) / c.p.stride_w + 1};
    Value r = c.residual ? in("r", random_tensor(ys, rng)) : Value{};
    HostTensor got = run_one(ops::conv2d(x, param("w", w), bias, c.p, r, c.residual ? 2.0f : 1.0f));
    HostTensor want = ops::ref::conv2d(host("x"), host("w"), c.bias ? &host("b") : nullptr, c.p,
                                       c.residual ? &host("r") : nullptr, c.residual ? 2.0f : 1.0f);
    // fp32 rounding grows as the square root of the sums' length past 1,024 terms (the
    // kernels and the reference add in different orders)
    const double terms = static_cast<double>(c.x[1] * c.k * c.k);
    Tol t = mtol({2e-6 * std::sqrt(std::max(1.0, terms / 1024)), 1e-6}, {2e-3, 1e-5});
    expect_close(got, want, t.rtol, t.atol, "conv2d " + to_string(c.x) + " k" + std::to_string(c.k));
  }
}

// Graphs built for CPU devices run 3x3 stride-1 convolutions with 128+ channels as
// Winograd F(4x4, 3x3) over 64+ tiles of 4x4 a sample, else as F(2x2, 3x3) over 64+
// tiles of 2x2 (on any device: the GPU kernel variants run its GEMM too). Tiles at
// every border, batches, no bias, residuals, chunks that end inside a sample.
TEST_P(OpTest, Conv2dWinograd) {
  // A form of graphs for CPU devices, which keep its transformed operands in fp32.
  // Graphs for matrix units never take it (fp16 operands would lose ~1e-2 there):
  // they run the Winograd cases' convolutions as implicit GEMMs, checked here.
  if (coopmat()) {
    for (const Shape& x : {Shape{1, 128, 32, 32}, Shape{2, 132, 32, 32}}) {
      reset();
      const int64_t co = x[1] == 128 ? 128 : 136;
      Value y = ops::conv2d(in("x", random_tensor(x, rng)), param("w", random_tensor({co, x[1], 3, 3}, rng, -0.1f, 0.1f)),
                            param("b", random_tensor({co}, rng)), ops::Conv2dParams{1, 1, 1, 1});
      EXPECT_EQ(g_->nodes().back().op->name(), "conv2d") << to_string(x);
      const HostTensor got = run_one(y);
      const Tol t = mtol({0, 0}, {2e-3, 1e-5});
      expect_close(got, ops::ref::conv2d(host("x"), host("w"), &host("b"), ops::Conv2dParams{1, 1, 1, 1}), t.rtol,
                   t.atol, "conv2d 3x3 on matrix units " + to_string(x));
    }
    return;
  }
  const ops::Conv2dParams same{1, 1, 1, 1};
  const std::string f4 = "conv2d_3x3_winograd", f2 = "conv2d_3x3_winograd2";
  struct C {
    Shape x;
    int64_t co;
    bool bias, residual;
    std::string kernel;
    uint64_t binding_elements = 0;  // a device limit: chunks smaller than the workspaces (0: none)
  };
  for (const C& c : std::vector<C>{{{1, 128, 32, 32}, 128, true, false, f4},
                                   {{2, 132, 32, 32}, 136, true, true, f4},
                                   {{1, 128, 36, 32}, 128, false, true, f4},
                                   // chunks of 64 tiles, one sample a window
                                   {{2, 128, 32, 32}, 128, true, true, f4, 64 * 36 * 128 + 64},
                                   // chunks of 40 tiles, ending inside the samples of 72
                                   {{2, 128, 32, 36}, 128, true, true, f4, 40 * 36 * 128 + 64},
                                   // 16 tiles of 4x4, 64 of 2x2
                                   {{1, 128, 16, 16}, 128, true, false, f2},
                                   {{2, 132, 16, 16}, 136, true, true, f2},
                                   // more rows than columns; 12 rows are not whole 4x4 tiles
                                   {{1, 128, 22, 12}, 128, false, true, f2},
                                   {{1, 128, 12, 24}, 128, true, false, f2},
                                   // 660 output channels (F(4x4) takes at most 640)
                                   {{1, 128, 32, 32}, 660, true, true, f2},
                                   // last tile rows that H does not fill: 2 of 4 rows, 1 of 2
                                   {{1, 128, 30, 32}, 128, true, true, f4},
                                   {{2, 128, 17, 16}, 128, true, true, f2},
                                   // chunks of 26 tiles (13 pairs), ending inside the samples of 64
                                   {{2, 128, 16, 16}, 128, true, true, f2, 26 * 16 * 128 + 64}}) {
    reset();
    g_->set_cpu_kernels(true);
    HostTensor w = random_tensor({c.co, c.x[1], 3, 3}, rng), b = random_tensor({c.co}, rng);
    Value x = in("x", random_tensor(c.x, rng));
    Value bias = c.bias ? param("b", b) : Value{};
    Value r = c.residual ? in("r", random_tensor({c.x[0], c.co, c.x[2], c.x[3]}, rng)) : Value{};
    Value y = ops::conv2d(x, param("w", w), bias, same, r, c.residual ? 2.0f : 1.0f);
    ASSERT_EQ(g_->nodes().back().op->name(), c.kernel) << to_string(c.x);
    // the transformed weights are fp32 in fp16 graphs too
    const int u = g_->find(c.kernel == f4 ? "w^winograd" : "w^winograd2");
    ASSERT_GE(u, 0);
    EXPECT_EQ(g_->value(u).dtype, DType::f32);
    g_->mark_output(y, "out");
    std::map<std::string, HostTensor> feed{{"x", host("x")}};
    if (c.residual) feed["r"] = host("r");
    Runtime& device = c.binding_elements ? small_binding_runtime(c.binding_elements) : rt();
    HostTensor got = run(device, *g_, feed, {"out"}).at("out");
    HostTensor want = ops::ref::conv2d(host("x"), host("w"), c.bias ? &host("b") : nullptr, same,
                                       c.residual ? &host("r") : nullptr, c.residual ? 2.0f : 1.0f);
    // F(4x4, 3x3)'s transforms (coefficients up to 8, U's 1/24) cost precision: about
    // 1e-5 of the output's range here, 5-10x the direct kernel's. F(2x2)'s (0.5 and 1)
    // cost little. fp16 graphs keep U, V and M in fp32: their error is the fp16
    // activations' and output's rounding, as for the direct kernel.
    const Tol t = mtol({c.kernel == f4 ? 3e-5 : 6e-6, 1e-6}, {2e-3, 1e-5});
    expect_close(got, want, t.rtol, t.atol, c.kernel + " " + to_string(c.x));
  }
  // a sample's bits do not depend on the samples beside it (chunks smaller than a
  // sample, so the GEMMs' rows split differently in the two runs)
  for (auto [shape, small, large] : {std::tuple{Shape{3, 128, 32, 36}, 40 * 36 * 128 + 64, 64 * 36 * 128 + 64},
                                     std::tuple{Shape{3, 128, 16, 20}, 26 * 16 * 128 + 64, 40 * 16 * 128 + 64}}) {
    HostTensor xs = random_tensor(shape, rng), w = random_tensor({128, 128, 3, 3}, rng);
    auto run_batch = [&](const HostTensor& x, uint64_t binding_elements) {
      Graph g(DType::f32);
      g.set_cpu_kernels(true);
      Value y = ops::conv2d(g.input("x", x.shape), g.param("w", w, DType::f32), Value{}, same);
      g.mark_output(y, "out");
      return run(small_binding_runtime(binding_elements), g, {{"x", x}}, {"out"}).at("out");
    };
    HostTensor one({1, shape[1], shape[2], shape[3]});
    const size_t per = one.data.size();
    std::copy(xs.data.begin() + per, xs.data.begin() + 2 * per, one.data.begin());
    HostTensor all = run_batch(xs, static_cast<uint64_t>(small)), alone = run_batch(one, static_cast<uint64_t>(large));
    EXPECT_TRUE(std::equal(alone.data.begin(), alone.data.end(), all.data.begin() + per)) << to_string(shape);
  }
  // not for graphs built for GPUs, nor below 128 channels or 64 tiles of 2x2 a sample,
  // however many samples (a member's result must not depend on its batch), nor above
  // 1280 output channels; F(4x4) not below 64 of its tiles
  struct NotTaken {
    bool cpu;
    Shape x;
    int64_t co;
    std::string kernel;
  };
  for (const NotTaken& c : std::vector<NotTaken>{{false, {1, 128, 32, 32}, 128, "conv2d_3x3"},
                                                 {true, {1, 64, 32, 32}, 128, "conv2d_3x3"},
                                                 {true, {3, 128, 12, 12}, 128, "conv2d_3x3"},
                                                 {true, {8, 128, 8, 8}, 128, "conv2d_3x3"},
                                                 {true, {1, 128, 13, 16}, 128, "conv2d_3x3"},
                                                 {true, {1, 128, 16, 16}, 1284, "conv2d_3x3"},
                                                 {true, {8, 128, 16, 16}, 128, f2}}) {
    reset();
    g_->set_cpu_kernels(c.cpu);
    ops::conv2d(in("x", random_tensor(c.x, rng)), param("w", random_tensor({c.co, c.x[1], 3, 3}, rng)), Value{}, same);
    // (graphs for matrix units take every convolution as one implicit GEMM)
    const std::string want = !c.cpu && coopmat() ? "conv2d" : c.kernel;
    EXPECT_EQ(g_->nodes().back().op->name(), want) << c.cpu << " " << to_string(c.x) << " -> " << c.co;
  }
}

TEST_P(OpTest, GroupNormWithAndWithoutSilu) {
  // H * W % 4 != 0 runs the one-kernel GroupNorm; the others the three steps over
  // texels: one chunk per slice (2 x 64 x 6 x 10), chunks ending mid-channel and a
  // short last chunk (1 x 24 x 36 x 36: 16 chunks of 64 texels, the last of 12),
  // 64 and 128 chunks per slice, and values far from 0 (the sums of squares)
  struct Case {
    Shape s;
    int groups;
    float lo = -3.0f, hi = 5.0f;
  };
  for (const Case& c : std::vector<Case>{{{1, 4, 3, 3}, 2}, {{2, 64, 5, 7}, 32}, {{3, 96, 1, 1}, 32}, {{1, 32, 33, 17}, 8},
                                         {{2, 64, 6, 10}, 32}, {{1, 24, 36, 36}, 8}, {{1, 16, 128, 128}, 16},
                                         {{1, 32, 128, 128}, 8}, {{2, 32, 16, 16}, 8, 1000.0f, 1001.0f}}) {
    const Shape& s = c.s;
    const int groups = c.groups;
    for (bool silu : {false, true}) {
      reset();
      HostTensor x = random_tensor(s, rng, c.lo, c.hi);
      Value y = ops::group_norm(in("x", x), groups, param("g", random_tensor({s[1]}, rng)), param("b", random_tensor({s[1]}, rng)),
                                1e-5f, silu);
      HostTensor got = run_one(y);
      Tol t = tol({1e-5, 1e-6}, {2e-3, 1e-5});
      // around 1000, the fp32 mean alone is off by up to half an ulp (3e-5), which
      // rstd (3.5) makes 1e-4 in y; a sum of squares that cancelled would be off by O(1)
      if (c.lo >= 1000.0f) t.atol = std::max(t.atol, 2e-4);
      expect_close(got, ops::ref::group_norm(host("x"), groups, host("g"), host("b"), 1e-5f, silu), t.rtol, t.atol,
                   "group_norm " + to_string(s));
    }
  }
}

TEST_P(OpTest, LayerNorm) {
  // {2, 77, 320} and {10, 256, 64}: the vec4 kernel; {3, 5, 33}, {1, 1}: the scalar one
  for (Shape s : {Shape{1, 1}, Shape{2, 77, 320}, Shape{3, 5, 33}, Shape{10, 256, 64}}) {
    reset();
    Value y = ops::layer_norm(in("x", random_tensor(s, rng, -2, 3)), param("g", random_tensor({s.back()}, rng)),
                              param("b", random_tensor({s.back()}, rng)), 1e-5f);
    HostTensor got = run_one(y);
    Tol t = tol({1e-5, 1e-6}, {2e-3, 1e-5});
    expect_close(got, ops::ref::layer_norm(host("x"), host("g"), host("b"), 1e-5f), t.rtol, t.atol, "layer_norm " + to_string(s));
  }
  // rows whose mean is 1000x their spread: the one-pass sums are taken around a row's
  // first value, so its variance does not cancel away
  reset();
  HostTensor x = random_tensor({4, 9, 64}, rng, -1, 1);
  for (float& v : x.data) v = 500.0f + 0.5f * v;
  Value y = ops::layer_norm(in("x", x), param("g", random_tensor({64}, rng)), param("b", random_tensor({64}, rng)), 1e-5f);
  HostTensor got = run_one(y);
  Tol t = tol({1e-4, 1e-6}, {2e-2, 1e-3});
  expect_close(got, ops::ref::layer_norm(host("x"), host("g"), host("b"), 1e-5f), t.rtol, t.atol, "layer_norm offset");
}

TEST_P(OpTest, AttentionSelfAndCross) {
  struct C {
    int64_t B, Nq, Nk, heads, D;
    int64_t max_scores = 0;  // GEMM path: the score elements per chunk (0: the default)
  };
  // Fused kernel: Nk not a multiple of 4 or under 32 (1001 keys run as a chain of
  // dispatches). GEMM path: 256, 1100, 300 keys, and chunks of samples (3 per chunk)
  // or of queries (24 rows per chunk, the last one short). A chunk's GEMMs batch the
  // larger of its samples and heads: 3 samples over 2 heads and 4 over 1 batch samples.
  // Graphs for CPU devices take the fused rows kernel wherever D is whole texels up
  // to 64 (every case but D = 128 and 512): 1 to 100 queries, with partial blocks
  // of 4 queries and of 4 keys (1, 2, 37, 77 and 1001 keys).
  for (const bool cpu : {false, true})
    for (const C& c : {C{1, 1, 1, 1, 8}, C{2, 37, 37, 2, 64}, C{2, 100, 2, 5, 64}, C{1, 65, 77, 3, 40},
                       C{1, 19, 23, 1, 512}, C{1, 6, 1001, 2, 64}, C{1, 70, 256, 1, 128}, C{2, 9, 1100, 2, 64},
                       C{1, 5, 300, 1, 512}, C{7, 20, 64, 2, 16, 3 * 20 * 2 * 64}, C{2, 100, 36, 3, 8, 24 * 3 * 36},
                       C{4, 40, 48, 1, 32}}) {
      reset();
      g_->set_cpu_kernels(cpu);
      Value q = in("q", random_tensor({c.B, c.Nq, c.heads * c.D}, rng, -2, 2));
      Value k = in("k", random_tensor({c.B, c.Nk, c.heads * c.D}, rng, -2, 2));
      Value v = in("v", random_tensor({c.B, c.Nk, c.heads * c.D}, rng));
      Value a = ops::attention(q, k, v, static_cast<int>(c.heads), std::nullopt, c.max_scores);
      const std::string what = "attention Nq=" + std::to_string(c.Nq) + " Nk=" + std::to_string(c.Nk) +
                               " D=" + std::to_string(c.D) + (cpu ? " (CPU graph)" : "");
      EXPECT_EQ(g_->nodes().back().op->name() == "attention_rows", cpu && c.D <= 64) << what;
      HostTensor got = run_one(a);
      HostTensor want = ops::ref::attention(host("q"), host("k"), host("v"), static_cast<int>(c.heads));
      Tol t = mtol({1e-5, 1e-6}, {2e-3, 1e-5});
      expect_close(got, want, t.rtol, t.atol, what);
    }
}

// A sample's attention has the same bits alone as in a batch (the memory plan splits
// the ensemble into member batches), though 4 samples over 2 heads batch the GEMMs
// over samples and 1 sample batches them over heads: D = 16 (packed fp16 GEMMs) and
// D = 12 (vec4 ones). On CPU-device graphs both take the fused rows kernel (D = 16:
// packed fp16 k and v).
TEST_P(OpTest, AttentionBitsDoNotDependOnTheBatch) {
  for (const bool cpu : {false, true})
    for (int64_t D : {16, 12}) {
      const int64_t B = 4, N = 32, heads = 2;
      HostTensor q = random_tensor({B, N, heads * D}, rng, -2, 2), k = random_tensor({B, N, heads * D}, rng, -2, 2),
                 v = random_tensor({B, N, heads * D}, rng);
      auto one = [&](const HostTensor& t, int64_t b) {
        HostTensor r({1, N, heads * D});
        std::copy(t.data.begin() + b * N * heads * D, t.data.begin() + (b + 1) * N * heads * D, r.data.begin());
        return r;
      };
      reset();
      g_->set_cpu_kernels(cpu);
      HostTensor all = run_one(ops::attention(in("q", q), in("k", k), in("v", v), static_cast<int>(heads)));
      reset();
      g_->set_cpu_kernels(cpu);
      HostTensor alone = run_one(ops::attention(in("q", one(q, 2)), in("k", one(k, 2)), in("v", one(v, 2)), static_cast<int>(heads)));
      EXPECT_TRUE(std::equal(alone.data.begin(), alone.data.end(), all.data.begin() + 2 * N * heads * D))
          << "D " << D << (cpu ? " (CPU graph)" : "");
    }
}

// The fused rows kernel takes 4, 8 or 16 queries an invocation by the attention's
// length (KernelOptions::attention_queries pins one): each query's sums run in the same
// order whatever the count, so all three give the same bits, and the reference's
// values. Query counts that leave the last invocation and SIMD vector part full,
// key counts with a partial block, packed fp16 k and v (D = 16, 8) and vec4 ones
// (D = 12); the first case takes 16 by default. Small head dimensions: the kernel's
// body is unrolled over D x queries, and 64 x 16 takes minutes to compile on Mesa
// 25. A CPU-device kernel, so the suite runs it on the device-kernel runtime only.
class AttentionRowsTest : public OpTest {};

TEST_P(AttentionRowsTest, QueryCountChangesNoBits) {
  struct C {
    int64_t B, Nq, Nk, heads, D;
  };
  for (const C& c : {C{1, 300, 1030, 2, 16}, C{2, 45, 37, 3, 8}, C{1, 130, 77, 2, 12}}) {
    const int64_t HD = c.heads * c.D;
    HostTensor q = random_tensor({c.B, c.Nq, HD}, rng, -2, 2), k = random_tensor({c.B, c.Nk, HD}, rng, -2, 2),
               v = random_tensor({c.B, c.Nk, HD}, rng);
    const std::string what = "Nq=" + std::to_string(c.Nq) + " Nk=" + std::to_string(c.Nk) + " D=" + std::to_string(c.D);
    std::vector<float> first;
    for (int count : {4, 8, 16}) {
      reset();
      KernelOptions pinned;
      pinned.cpu = true;
      pinned.attention_queries = count;
      g_->set_kernels(pinned);
      Value a = ops::attention(in("q", q), in("k", k), in("v", v), static_cast<int>(c.heads));
      ASSERT_EQ(g_->nodes().back().op->name(), "attention_rows") << what;
      HostTensor got = run_one(a);
      Tol t = mtol({1e-5, 1e-6}, {2e-3, 1e-5});
      expect_close(got, ops::ref::attention(host("q"), host("k"), host("v"), static_cast<int>(c.heads)), t.rtol,
                   t.atol, what + ", " + std::to_string(count) + " queries");
      if (first.empty()) first = got.data;
      EXPECT_TRUE(got.data == first) << what << ": " << count << " queries against 4";
    }
  }
}

// One k and v [1, Nk, H*D] for every sample (the U-Net's cross attention on the one
// empty-text context): the same bits as k and v repeated for each sample, and the
// reference's values. Fused kernel (77 keys, and a chain of 2 links), GEMMs batched
// over samples (3 samples, 2 heads) and over heads (2 samples, 4 heads; D = 12: vec4
// GEMMs), chunks of 2 samples.
TEST_P(OpTest, AttentionSharedKeysAndValues) {
  struct C {
    int64_t B, Nq, Nk, heads, D, max_scores = 0;
  };
  for (const bool cpu : {false, true})
    for (const C& c : {C{3, 20, 77, 2, 8}, C{2, 5, 1001, 1, 64}, C{3, 24, 64, 2, 16}, C{2, 24, 64, 4, 12},
                       C{5, 8, 32, 1, 16, 2 * 8 * 32}}) {
      const int64_t HD = c.heads * c.D;
      HostTensor q = random_tensor({c.B, c.Nq, HD}, rng, -2, 2), k = random_tensor({1, c.Nk, HD}, rng, -2, 2),
                 v = random_tensor({1, c.Nk, HD}, rng);
      auto repeated = [&](const HostTensor& t) {
        HostTensor r({c.B, c.Nk, HD});
        for (int64_t b = 0; b < c.B; ++b) std::copy(t.data.begin(), t.data.end(), r.data.begin() + b * c.Nk * HD);
        return r;
      };
      const std::string what = "shared k/v B=" + std::to_string(c.B) + " Nk=" + std::to_string(c.Nk) + (cpu ? " (CPU graph)" : "");
      reset();
      g_->set_cpu_kernels(cpu);
      HostTensor shared = run_one(ops::attention(in("q", q), in("k", k), in("v", v), static_cast<int>(c.heads),
                                                 std::nullopt, c.max_scores));
      Tol t = mtol({1e-5, 1e-6}, {2e-3, 1e-5});
      expect_close(shared, ops::ref::attention(host("q"), host("k"), host("v"), static_cast<int>(c.heads)), t.rtol,
                   t.atol, what);
      reset();
      g_->set_cpu_kernels(cpu);
      HostTensor each = run_one(ops::attention(in("q", q), in("k", repeated(k)), in("v", repeated(v)),
                                               static_cast<int>(c.heads), std::nullopt, c.max_scores));
      EXPECT_TRUE(shared.data == each.data) << what;
    }
}

TEST_P(OpTest, ConcatAndUpsample) {
  reset();
  HostTensor got = run_one(ops::concat({in("a", random_tensor({2, 3, 5, 7}, rng)), in("b", random_tensor({2, 4, 5, 7}, rng)),
                                        in("c", random_tensor({2, 1, 5, 7}, rng))}, 1));
  expect_close(got, ops::ref::concat({&host("a"), &host("b"), &host("c")}, 1), 0, 0, "concat dim 1");
  reset();
  got = run_one(ops::concat({in("a", random_tensor({3, 5}, rng)), in("b", random_tensor({3, 2}, rng))}, -1));
  expect_close(got, ops::ref::concat({&host("a"), &host("b")}, -1), 0, 0, "concat last");
  // rows of whole texels (the vec4 kernel); the second's grid stride wraps rows
  for (auto [c1, c2, hw] : std::vector<std::array<int64_t, 3>>{{3, 5, 4}, {40, 24, 16}}) {
    reset();
    got = run_one(ops::concat({in("a", random_tensor({2, c1, hw, 2 * hw}, rng)), in("b", random_tensor({2, c2, hw, 2 * hw}, rng))}, 1));
    expect_close(got, ops::ref::concat({&host("a"), &host("b")}, 1), 0, 0, "concat texel rows");
  }
  // {3, 6, 6, 12} and {40, 34, 80, 68}: exact 2x with even rows (the vec4 kernel; the second's
  // grid stride wraps rows)
  for (auto [h, w, oh, ow] : std::vector<std::array<int64_t, 4>>{
           {3, 5, 6, 10}, {4, 4, 7, 9}, {5, 3, 5, 3}, {7, 7, 3, 2}, {3, 6, 6, 12}, {40, 34, 80, 68}}) {
    reset();
    got = run_one(ops::upsample_nearest(in("x", random_tensor({2, 3, h, w}, rng)), oh, ow));
    expect_close(got, ops::ref::upsample_nearest(host("x"), oh, ow), 0, 0, "upsample");
  }
}

// Against numbers diffusers 0.25 made (get_timestep_embedding, the U-Net's time_proj:
// tools/golden/make_golden.py --only timestep), not against a reference that shares
// the op's formula; the CPU reference is held to them too. Odd dimensions end in a
// zero column, as diffusers pads them. PyTorch's fp32 exp (SLEEF) is one unit in the
// last place off the correctly rounded frequency at 16 of SD's 160, which moves the
// argument at t = 999 by up to 6e-5: hence 1e-4 against diffusers, and the kernel
// held to its reference at 2e-6.
TEST_P(OpTest, TimestepEmbeddingMatchesDiffusers) {
  const std::string golden = std::string(DIFFCALIB_SOURCE_DIR) + "/tests/golden/";
  std::ifstream spec_file(golden + "timestep.json");
  const nlohmann::json spec = nlohmann::json::parse(spec_file);
  const std::vector<float> steps = spec["timesteps"].get<std::vector<float>>();
  const int64_t n = static_cast<int64_t>(steps.size());
  ASSERT_EQ(spec["cases"].size(), 3u);
  for (const auto& c : spec["cases"]) {
    const int dim = c["dim"].get<int>();
    const bool flip = c["flip_sin_to_cos"].get<bool>();
    const float shift = c["freq_shift"].get<float>();
    const HostTensor want = io::read_npy(golden + c["name"].get<std::string>() + ".npy");
    ASSERT_EQ(want.shape, (Shape{n, dim})) << c["name"];
    reset();
    HostTensor t({n}, steps);
    inputs_["t"] = t;
    Value tv = g_->input("t", {n}, DType::f32);
    HostTensor got = run_one(ops::timestep_embedding(tv, dim, flip, shift));
    const std::string what = "timestep_embedding " + c["name"].get<std::string>();
    const HostTensor ref = ops::ref::timestep_embedding(t, dim, flip, shift);
    Tol tl = tol({0, 2e-6}, {0, 1e-3});
    expect_close(got, ref, tl.rtol, tl.atol, what + " against the CPU reference");
    Tol td = tol({0, 1e-4}, {0, 1e-3});
    expect_close(got, want, td.rtol, td.atol, what + " against diffusers");
    expect_close(ref, want, 0, 1e-4, what + ": the CPU reference against diffusers");
  }
}

INSTANTIATE_TEST_SUITE_P(Precision, OpTest,
                         ::testing::Combine(::testing::Values(DType::f32, DType::f16),
                                            ::testing::Values(Family::device, Family::gpu, Family::coopmat)),
                         case_name);
INSTANTIATE_TEST_SUITE_P(Precision, AttentionRowsTest,
                         ::testing::Combine(::testing::Values(DType::f32, DType::f16), ::testing::Values(Family::device)),
                         case_name);

// The cooperative-matrix kernels size a workgroup for subgroups of one size
// (KernelOptions::coopmat_subgroup_size); drivers may make them another (AMD's
// wave32 and wave64; lavapipe's follow LP_NATIVE_VECTOR_WIDTH). Planned for half the
// device's size, the subgroups take the tile's slots in two passes; planned for
// twice, half of them only stage. Each slot sums in the same order whichever
// subgroup takes it, so all three give the same bits, and the reference's values.
class CoopmatSubgroups : public VulkanTest {
 protected:
  void SetUp() override { SKIP_WITHOUT_COOPMAT(); }
};

// Graphs for matrix units run their products there: GEMMs, convolutions (any kernel)
// and attention, self and cross, up to head dimension 128; nothing else (a runtime
// of its own, so other tests' kernels do not count).
TEST_F(CoopmatSubgroups, ProductsRunOnMatrixUnits) {
  std::mt19937 rng(12);
  std::unique_ptr<Runtime> rt = budget_runtime(0, "coopmat");
  Graph g(DType::f16);
  g.set_kernels(rt->context().kernels());
  const HostTensor x = random_tensor({1, 16, 8, 8}, rng), w = random_tensor({16, 16, 3, 3}, rng);
  const HostTensor t = random_tensor({1, 64, 128}, rng), c = random_tensor({1, 77, 128}, rng);
  g.mark_output(ops::conv2d(g.input("x", x.shape), g.param("w", w, DType::f16), Value{}, ops::Conv2dParams::same(3)), "y");
  Value tokens = g.input("t", t.shape), context = g.input("c", c.shape);
  Value self = ops::attention(tokens, tokens, tokens, 2), cross = ops::attention(tokens, context, context, 1);
  g.mark_output(ops::matmul(self, g.reshape(cross, {1, 128, 64})), "z");
  const auto out = run(*rt, g, {{"x", x}, {"t", t}, {"c", c}}, {"y", "z"});
  const ops::Conv2dParams same = ops::Conv2dParams::same(3);
  expect_close(out.at("y"), ops::ref::conv2d(rounded_to_half(x), rounded_to_half(w), nullptr, same), 2e-3, 1e-5,
               "conv2d on matrix units");
  for (const char* kernel : {"conv_coopmat", "attention_coopmat", "gemm_coopmat"})
    EXPECT_TRUE(rt->pipelines().made(kernel)) << kernel << " never ran";
  for (const char* kernel : {"conv2d", "conv3x3_vec4", "attention", "gemm_tiled", "softmax_rows"})
    EXPECT_FALSE(rt->pipelines().made(kernel)) << kernel << " ran where matrix units should have";
  for (const std::string& m : rt->context().take_validation_messages()) ADD_FAILURE() << "validation: " << m;
}

TEST_F(CoopmatSubgroups, AnyPlannedSizeGivesTheSameBits) {
  std::mt19937 rng(11);
  const int device = static_cast<int>(coopmat_runtime()->context().limits().max_subgroup_size);
  const HostTensor x = random_tensor({70, 100}, rng), w = random_tensor({90, 100}, rng), b = random_tensor({90}, rng);
  const HostTensor r = random_tensor({70, 90}, rng), wg = random_tensor({80, 100}, rng);
  const HostTensor cx = random_tensor({2, 20, 9, 11}, rng), cw = random_tensor({24, 20, 3, 3}, rng);
  const HostTensor cb = random_tensor({24}, rng);
  const ops::Conv2dParams same{1, 1, 1, 1}, vae{2, 2, 0, 0, 1, 1};
  struct Case {
    std::string what;
    std::function<Value(Graph&)> build;
    HostTensor want;
    std::map<std::string, HostTensor> feed;
  };
  const auto f32 = DType::f32;
  const std::vector<Case> cases{
      {"linear",
       [&](Graph& g) {
         return ops::linear(g.input("x", x.shape), g.param("w", w, f32), g.param("b", b, f32), g.input("r", r.shape));
       },
       ops::ref::linear(x, w, &b, &r), {{"x", x}, {"r", r}}},
      {"linear_geglu", [&](Graph& g) { return ops::linear_geglu(g.input("x", x.shape), g.param("w", wg, f32)); },
       ops::ref::geglu(ops::ref::linear(x, wg, nullptr, nullptr)), {{"x", x}}},
      {"conv2d 3x3",
       [&](Graph& g) { return ops::conv2d(g.input("cx", cx.shape), g.param("cw", cw, f32), g.param("cb", cb, f32), same); },
       ops::ref::conv2d(cx, cw, &cb, same), {{"cx", cx}}},
      {"conv2d 3x3 stride 2",
       [&](Graph& g) { return ops::conv2d(g.input("cx", cx.shape), g.param("cw", cw, f32), Value{}, vae); },
       ops::ref::conv2d(cx, cw, nullptr, vae), {{"cx", cx}}},
      {"attention",
       [&](Graph& g) { Value t = g.input("x", x.shape); Value t3 = g.reshape(t, {1, 70, 100}); return ops::attention(t3, t3, t3, 2); },
       ops::ref::attention(HostTensor({1, 70, 100}, x.data), HostTensor({1, 70, 100}, x.data), HostTensor({1, 70, 100}, x.data), 2), {{"x", x}}}};
  for (const Case& c : cases) {
    std::vector<HostTensor> got;
    for (const int planned : {device, std::max(1, device / 2), 2 * device}) {
      Runtime& rt = *coopmat_runtime(planned);
      Graph g(DType::f32);
      g.set_kernels(rt.context().kernels());
      g.mark_output(c.build(g), "out");
      got.push_back(run(rt, g, c.feed, {"out"}).at("out"));
      expect_close(got.back(), c.want, 2e-3, 1e-5, c.what + ", planned for subgroups of " + std::to_string(planned));
    }
    EXPECT_EQ(got[0].data, got[1].data) << c.what << ": planned for " << device / 2 << " lanes (two passes)";
    EXPECT_EQ(got[0].data, got[2].data) << c.what << ": planned for " << 2 * device << " lanes (spare subgroups)";
  }
}

// fp16 outputs through storage buffers (float16_t stores) round to nearest even,
// as PyTorch's .half(); lavapipe's R16F texel stores (the fallback) may round
// differently, by at most one unit in the last place. Both turn an overflow into NaN.
TEST(StorageOutputs, Fp16OutputsRoundToNearestEven) {
  std::mt19937 rng(5);
  HostTensor x = random_tensor({4, 1000}, rng, -4.0f, 4.0f);
  for (float& v : x.data) v = round_to_half(v);
  const float third = 1.0f / 3.0f;
  Graph g(DType::f16);
  Value xv = g.input("x", x.shape);
  g.mark_output(ops::scale(xv, third), "y");
  g.mark_output(ops::scale(xv, 3e4f), "big");
  // the storage path must be the one runtime() takes (not so with DIFFCALIB_STORAGE_OUTPUTS=0)
  ASSERT_TRUE(runtime().context().storage_outputs() && runtime().context().limits().storage16)
      << "runtime() does not write fp16 outputs through storage buffers";
  auto storage = run(runtime(), g, {{"x", x}}, {"y", "big"});
  auto texel = run(texel_output_runtime(), g, {{"x", x}}, {"y", "big"});
  int nans = 0;
  for (size_t i = 0; i < x.data.size(); ++i) {
    const float want = round_to_half(x.data[i] * third);
    EXPECT_EQ(storage["y"].data[i], want) << i;
    EXPECT_LE(std::abs(texel["y"].data[i] - want), std::abs(want) / 1024.0f + 6e-8f) << i;
    const float big = x.data[i] * 3e4f;
    if (std::abs(big) > 65504.0f) {
      EXPECT_TRUE(std::isnan(storage["big"].data[i]) && std::isnan(texel["big"].data[i])) << i;
      ++nans;
    } else {
      EXPECT_EQ(storage["big"].data[i], round_to_half(big)) << i;
    }
  }
  EXPECT_GT(nans, 0);
}

// CPU devices add a 3x3 convolution's input channels in slices; an fp16 output must
// still be rounded once, from fp32 partial sums (the workspace), not after every
// slice. 520 channels make 5 slices (2 x 64 pixels: more than 64, so sliced): rounding each
// partial sum would leave many outputs an ulp off the double reference rounded to fp16.
TEST(Conv2dFp16, ChannelSlicesRoundOnce) {
  std::mt19937 rng(8);
  HostTensor x = random_tensor({2, 520, 4, 16}, rng), w = random_tensor({16, 520, 3, 3}, rng);
  HostTensor b = random_tensor({16}, rng);
  for (HostTensor* t : {&x, &w, &b})
    for (float& v : t->data) v = round_to_half(v);
  Graph g(DType::f16);
  g.mark_output(ops::conv2d(g.input("x", x.shape, DType::f16), g.param("w", w, DType::f16),
                            g.param("b", b, DType::f16), ops::Conv2dParams::same(3)),
                "y");
  const HostTensor y = run(runtime(), g, {{"x", x}}, {"y"}).at("y");
  const HostTensor ref = ops::ref::conv2d(x, w, &b, ops::Conv2dParams::same(3));
  size_t exact = 0;
  for (size_t i = 0; i < ref.data.size(); ++i) {
    const float want = round_to_half(ref.data[i]);
    const float ulp = std::ldexp(1.0f, std::ilogb(std::max(std::abs(want), 6.1e-5f)) - 10);
    // 2 ulps: the fp32 sum of 4,680 products can move a result near zero one ulp of
    // fp16 further; the exact count below is what tells one rounding from five
    EXPECT_LE(std::abs(y.data[i] - want), 2 * ulp) << i;
    exact += y.data[i] == want;
  }
  EXPECT_GE(exact, ref.data.size() * 97 / 100);
}

// ---- tensors larger than one binding ----------------------------------------------------------

class SplitTest : public VulkanTest {
 protected:
  std::mt19937 rng{99};
};

// With a per-binding limit of 4096 elements every op below must split its dispatch
// into windows; the result must not change.
void expect_split_graph_unchanged(Runtime& small, std::mt19937& rng) {
  Graph g;
  // conv1 splits by sample (2400 elements each), conv2 by output channel (4800 per sample),
  // group norm between (sample, group) slices.
  HostTensor x = random_tensor({3, 8, 10, 10}, rng), w = random_tensor({24, 8, 3, 3}, rng), b = random_tensor({24}, rng);
  HostTensor w2 = random_tensor({48, 24, 3, 3}, rng), gw = random_tensor({48}, rng), gb = random_tensor({48}, rng);
  Value xv = g.input("x", x.shape);
  Value conv = ops::conv2d(xv, g.param("w", w, DType::f32), g.param("b", b, DType::f32), ops::Conv2dParams::same(3));
  Value conv2 = ops::conv2d(conv, g.param("w2", w2, DType::f32), {}, ops::Conv2dParams::same(3));
  Value gn = ops::group_norm(conv2, 8, g.param("gw", gw, DType::f32), g.param("gb", gb, DType::f32), 1e-5f, true);
  Value sum = ops::add(conv, ops::scale(conv, 2.0f));
  Value up = ops::upsample_nearest2x(sum);
  HostTensor lw = random_tensor({40, 24}, rng);
  Value tokens = ops::linear_from_channels(sum, g.param("lw", lw, DType::f32));
  Value att = ops::attention(tokens, tokens, tokens, 2);
  Value cat = ops::concat({sum, conv}, 1);
  g.mark_output(gn, "gn");
  g.mark_output(up, "up");
  g.mark_output(att, "att");
  g.mark_output(cat, "cat");
  auto got = run(small, g, {{"x", x}}, {"gn", "up", "att", "cat"});
  // Splitting changes no arithmetic: the same graph without splits gives the same
  // bits, and so does writing every output through texel buffers instead of the
  // storage buffers fp32 outputs get
  auto whole = run(runtime(), g, {{"x", x}}, {"gn", "up", "att", "cat"});
  auto texel = run(texel_output_runtime(), g, {{"x", x}}, {"gn", "up", "att", "cat"});
  for (const char* name : {"gn", "up", "att", "cat"}) {
    EXPECT_EQ(got[name].data, whole[name].data) << name;
    EXPECT_EQ(texel[name].data, whole[name].data) << name;
  }

  HostTensor rc = ops::ref::conv2d(x, w, &b, ops::Conv2dParams::same(3));
  HostTensor rc2 = ops::ref::conv2d(rc, w2, nullptr, ops::Conv2dParams::same(3));
  HostTensor rs = ops::ref::binary(ops::BinaryOp::add, rc, ops::ref::unary(ops::UnaryOp::scale, rc, 2.0f));
  expect_close(got["gn"], ops::ref::group_norm(rc2, 8, gw, gb, 1e-5f, true), 1e-5, 1e-6, "split conv + group norm");
  expect_close(got["up"], ops::ref::upsample_nearest(rs, 20, 20), 1e-5, 1e-6, "split upsample");
  // (attention over these large tokens is ill-conditioned against a reference fed
  // double-rounded tokens; the bit comparison above covers it)
  expect_close(got["cat"], ops::ref::concat({&rs, &rc}, 1), 1e-5, 1e-6, "split concat");
}

// One 300 x 50 -> 30 linear layer, whose rows split under a 4096-element binding
// limit: the CPU reference, and the same bits as the unsplit runtime.
void expect_split_linear_matches(Runtime& split, std::mt19937& rng, const std::string& what) {
  Graph g;
  HostTensor x = random_tensor({300, 50}, rng), w = random_tensor({30, 50}, rng);
  g.mark_output(ops::linear(g.input("x", x.shape), g.param("w", w, DType::f32)), "y");
  auto got = run(split, g, {{"x", x}}, {"y"});
  EXPECT_EQ(got["y"].data, run(runtime(), g, {{"x", x}}, {"y"})["y"].data) << what;
  expect_close(got["y"], ops::ref::linear(x, w, nullptr, nullptr), 2e-6, 1e-6, what);
}

TEST_F(SplitTest, OpsSplitWhenTensorsExceedOneBinding) {
  expect_split_graph_unchanged(small_binding_runtime(4096), rng);
}

// The same windows with buffer offsets aligned to 256 bytes, the most the Vulkan
// spec lets a device ask (lavapipe asks 16): views then start up to 63 fp32
// elements before their window, and every kernel must honour that shift.
TEST_F(SplitTest, WindowsHonourTheStrictestOffsetAlignment) {
  RuntimeOptions o;
  o.context.validation = runtime().context().validation_enabled();
  o.context.max_binding_elements = 4096;
  o.context.min_offset_alignment = 256;
  Runtime strict(o);
  ASSERT_EQ(strict.context().limits().min_texel_offset_alignment, 256u);
  ASSERT_EQ(strict.context().limits().min_storage_offset_alignment, 256u);
  expect_split_graph_unchanged(strict, rng);
  expect_split_linear_matches(strict, rng, "split linear, 256-byte offsets");
  for (const auto& m : strict.context().take_validation_messages()) ADD_FAILURE() << "validation: " << m;

  o.context.min_offset_alignment = 96;
  EXPECT_THROW(Runtime bad(o), Error);
}

TEST_F(SplitTest, GemmSplitsRowsOfOneLargeMatrix) {
  expect_split_linear_matches(small_binding_runtime(4096), rng, "split linear");
}

// A real tensor above lavapipe's 128 MiB storage-buffer range (160 MiB of fp32).
TEST_F(SplitTest, TensorLargerThan128MiB) {
  const int64_t n = 40 * 1024 * 1024 + 3;
  ASSERT_GT(n * 4, int64_t(128) << 20);
  Graph g;
  Value a = g.input("a", {n});
  Value b = g.input("b", {1});
  g.mark_output(ops::binary(ops::BinaryOp::mul, a, b, 1.0f), "y");
  HostTensor x({n});
  for (int64_t i = 0; i < n; ++i) x.data[i] = static_cast<float>(i % 1000) - 500.0f;
  auto got = run(runtime(), g, {{"a", x}, {"b", HostTensor({1}, std::vector<float>{0.5f})}}, {"y"});
  int64_t wrong = 0;
  int64_t first_wrong = -1;
  for (int64_t i = 0; i < n; ++i)
    if (got["y"].data[i] != x.data[i] * 0.5f) {
      if (first_wrong < 0) first_wrong = i;
      ++wrong;
    }
  EXPECT_EQ(wrong, 0) << "first wrong element " << first_wrong;
}

// ---- bad input to the builder ------------------------------------------------------------------

TEST(OpErrors, InvalidShapesNameTheOpAndShapes) {
  Graph g;
  Value x = g.input("x", {1, 3, 8, 8});
  Value w = g.param("w", {4, 5, 3, 3}, std::vector<float>(180), DType::f32);
  try {
    ops::conv2d(x, w, {}, ops::Conv2dParams::same(3));
    FAIL();
  } catch (const Error& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("conv2d"), std::string::npos) << m;
    EXPECT_NE(m.find("[1, 3, 8, 8]"), std::string::npos) << m;
    EXPECT_NE(m.find("[4, 5, 3, 3]"), std::string::npos) << m;
  }
  EXPECT_THROW(ops::add(x, g.input("y", {2, 8})), Error);
  EXPECT_THROW(ops::group_norm(x, 2, g.input("gg", {3}), g.input("gb", {3}), 1e-5f), Error);
  EXPECT_THROW(ops::attention(g.input("q", {1, 4, 10}), g.input("k", {1, 4, 10}), g.input("v", {1, 4, 10}), 3), Error);
  EXPECT_THROW(ops::linear(g.input("l", {2, 7}), g.input("lw", {3, 8})), Error);
  EXPECT_THROW(g.input("bad", {2, 0, 3}), Error);
  EXPECT_THROW(g.reshape(x, {5, 5}), Error);
  EXPECT_THROW(ops::concat({x, g.input("c", {1, 3, 8, 9})}, 1), Error);
}

