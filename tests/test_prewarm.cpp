// Kernel compiles in a compile process (prewarm::Prewarmer): a program lists each kernel and
// view format it dispatches once, the process's device compiles every one of them with
// valid Vulkan usage, the results are the same bits, what was compiled (there or by a
// run) is remembered in the cache folder so no later runtime compiles it again, and the
// caller's process may exit while a compile is under way.
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <optional>
#include <random>
#include <set>
#include <thread>

#include "engine/ops/ops.h"
#include "engine/prewarm/prewarmer.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;

namespace {

// A few kernels of different kinds, formats and binding counts.
std::unique_ptr<Graph> small_graph(int linears, DType dt = DType::f32, bool conv = true) {
  std::mt19937 rng(3);
  auto g = std::make_unique<Graph>(dt);
  g->set_cpu_kernels(runtime().context().cpu_kernels());
  Value x = g->input("x", {1, 32, 8, 8}, dt);
  Value h = ops::group_norm(x, 32, g->param("gn.w", random_tensor({32}, rng), DType::f32),
                            g->param("gn.b", random_tensor({32}, rng), DType::f32), 1e-5f, true);
  if (conv)
    h = ops::conv2d(h, g->param("conv.w", random_tensor({32, 32, 3, 3}, rng, -0.1f, 0.1f), dt),
                    g->param("conv.b", random_tensor({32}, rng), dt), ops::Conv2dParams::same(3));
  Value t = g->reshape(h, {1, 32, 64});
  for (int i = 0; i < linears; ++i)
    t = ops::linear(t, g->param("lin" + std::to_string(i), random_tensor({64, 64}, rng, -0.1f, 0.1f), dt));
  g->mark_output(t, "out");
  return g;
}

HostTensor input_x() {
  std::mt19937 rng(5);
  return random_tensor({1, 32, 8, 8}, rng);
}

// The bytes under `dir` once they stop changing (the driver writes its cache on a
// thread of its own).
uint64_t settled_bytes(const std::filesystem::path& dir) {
  auto bytes = [&] {
    uint64_t n = 0;
    std::error_code ec;
    for (auto it = std::filesystem::recursive_directory_iterator(dir, ec); !ec && it != decltype(it)();
         it.increment(ec))
      if (it->is_regular_file(ec)) n += it->file_size(ec);
    return n;
  };
  uint64_t last = bytes();
  for (int i = 0; i < 50; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    const uint64_t now = bytes();
    if (now == last) return now;
    last = now;
  }
  return last;
}

std::unique_ptr<Runtime> runtime_with_cache(const std::filesystem::path& dir) {
  RuntimeOptions o;
  o.context.validation = runtime().context().validation_enabled();
  o.context.cache_dir = dir.string();
  return std::make_unique<Runtime>(o);
}

class PrewarmTest : public TempDirTest {
 protected:
  // The runtimes below get no Prewarmer of their own: each test makes its own.
  void SetUp() override {
    TempDirTest::SetUp();
    setenv("DIFFCALIB_PREWARM", "0", 1);
    if (const char* m = std::getenv("MESA_SHADER_CACHE_DIR")) mesa_dir_ = m;
  }
  void TearDown() override {
    unsetenv("DIFFCALIB_PREWARM");
    unsetenv("DIFFCALIB_PREWARM_PROGRAM");
    unsetenv("DIFFCALIB_PREWARM_LOG");
    if (mesa_dir_) setenv("MESA_SHADER_CACHE_DIR", mesa_dir_->c_str(), 1);
    else unsetenv("MESA_SHADER_CACHE_DIR");
    TempDirTest::TearDown();
  }
  std::optional<std::string> mesa_dir_;

  // The kernels of small_graph(1) on `rt`, all but the last listed as ran in its
  // cache folder (a Prewarmer told so).
  std::vector<vk::KernelUse> uses_all_but_the_last_ran(Runtime& rt) {
    auto g = small_graph(1);
    Executor ex(rt, *g);
    const auto uses = ex.kernel_uses();
    prewarm::Prewarmer w(rt.context());
    w.ran({uses.begin(), uses.end() - 1});
    return uses;
  }
};

}  // namespace

TEST(KernelUses, EachKernelAndViewFormatOnceInOrderOfFirstUse) {
  auto one = small_graph(1), three = small_graph(3);
  Executor a(runtime(), *one), b(runtime(), *three);
  const auto uses = a.kernel_uses();
  ASSERT_GE(uses.size(), 3u);  // group norm's passes, the convolution, the linear layer
  EXPECT_EQ(uses, b.kernel_uses()) << "the same linear layer twice more adds no kernel";
  std::set<vk::KernelUse> distinct(uses.begin(), uses.end());
  EXPECT_EQ(distinct.size(), uses.size());
  EXPECT_GT(b.program().dispatches(), uses.size());
  for (const auto& u : uses) {
    ASSERT_GE(u.bindings.size(), 2u) << u.shader;
    for (size_t i = 0; i + 1 < u.bindings.size(); ++i)
      EXPECT_NE(u.bindings[i].format, VK_FORMAT_UNDEFINED) << u.shader << ": inputs are texel views";
  }
  // fp16 activations are other views, so other kernels (the norm's fp32 statistics are not)
  auto half = small_graph(1, DType::f16);
  Executor c(runtime(), *half);
  const auto half_uses = c.kernel_uses();
  const auto is_new = [&](const vk::KernelUse& u) { return std::count(uses.begin(), uses.end(), u) == 0; };
  const auto new_ones = std::count_if(half_uses.begin(), half_uses.end(), is_new);
  EXPECT_GE(new_ones, 2) << "the convolution and the linear layer read fp16 views";
}

TEST_F(PrewarmTest, TheCompileProcessCompilesEveryKernelAndTheResultsAreTheSameBits) {
  // A driver cache of its own, empty, so that every kernel compiles here (Mesa reads
  // MESA_SHADER_CACHE_DIR when a Vulkan instance opens the device).
  const std::filesystem::path mesa = dir_ / "mesa";
  setenv("MESA_SHADER_CACHE_DIR", mesa.c_str(), 1);  // TearDown restores it
  auto rt = runtime_with_cache(dir_ / "pipelines");
  auto g = small_graph(2, DType::f32, false);
  ASSERT_EQ(rt->warmer(), nullptr);
  prewarm::Prewarmer w(rt->context());
  Executor ex(*rt, *g);
  const auto uses = ex.kernel_uses();
  const uint64_t before = settled_bytes(mesa);
  w.warm(uses);
  w.wait_idle();
  EXPECT_EQ(w.failure(), "");
  EXPECT_EQ(w.compiled(), uses.size());
  for (const auto& m : w.take_validation_messages()) ADD_FAILURE() << "compile process: " << m;
  const uint64_t warmed = settled_bytes(mesa);

  ex.set_input("x", input_x().data);
  ex.run();
  w.ran(uses);
  const uint64_t ran = settled_bytes(mesa);
  if (rt->context().info().driver_id == VK_DRIVER_ID_MESA_LLVMPIPE) {
    EXPECT_GT(warmed, before) << "the compile process wrote its compiles to the driver's cache";
    EXPECT_EQ(ran, warmed) << "the run found every kernel there (its views keyed alike) and compiled none";
  }
  const HostTensor got = ex.read("out");
  Executor plain(runtime(), *g);
  plain.set_input("x", input_x().data);
  plain.run();
  const HostTensor want = plain.read("out");
  ASSERT_EQ(got.data.size(), want.data.size());
  EXPECT_EQ(std::memcmp(got.data.data(), want.data.data(), got.data.size() * sizeof(float)), 0);

  // A later runtime on the same cache folder knows them all: nothing to compile.
  prewarm::Prewarmer again(rt->context());
  again.warm(uses);
  again.wait_idle();
  EXPECT_EQ(again.compiled(), 0u);
}

TEST_F(PrewarmTest, KernelsThatRanAreNotCompiledAgainAndNewOnesAre) {
  auto rt = runtime_with_cache(dir_);
  const auto uses = uses_all_but_the_last_ran(*rt);
  prewarm::Prewarmer w(rt->context());
  w.warm(uses);
  w.wait_idle();
  EXPECT_EQ(w.compiled(), 1u);
  EXPECT_EQ(w.failure(), "");
  for (const auto& m : w.take_validation_messages()) ADD_FAILURE() << "compile process: " << m;
}

TEST_F(PrewarmTest, TheLogListsEveryKernelOfAProgramCompiledOrNot) {
  auto rt = runtime_with_cache(dir_);
  const auto uses = uses_all_but_the_last_ran(*rt);
  const auto log = dir_ / "kernels.txt";
  setenv("DIFFCALIB_PREWARM_LOG", log.c_str(), 1);
  prewarm::Prewarmer w(rt->context());
  w.warm(uses);
  w.warm(uses);  // appended again
  w.wait_idle();
  EXPECT_EQ(w.compiled(), 1u);
  std::ifstream f(log);
  std::vector<std::string> lines;
  for (std::string line; std::getline(f, line);) lines.push_back(line);
  ASSERT_EQ(lines.size(), 2 * uses.size());
  for (size_t i = 0; i < lines.size(); ++i) {
    const vk::KernelUse& u = uses[i % uses.size()];
    EXPECT_EQ(lines[i].rfind(u.shader + " ", 0), 0u) << lines[i];
    EXPECT_EQ(lines[i], lines[i % uses.size()]);
  }
}

TEST_F(PrewarmTest, KernelsTheRunHasReachedAreLeftToIt) {
  // A runtime that tracks its programs' progress (it has a Prewarmer of its own),
  // and a second Prewarmer that is told of the events only after the run set them.
  setenv("DIFFCALIB_PREWARM", "1", 1);
  auto rt = runtime_with_cache(dir_);
  ASSERT_NE(rt->warmer(), nullptr);
  auto g = small_graph(1);
  Executor ex(*rt, *g);
  const auto uses = ex.kernel_uses();
  const auto progress = ex.kernel_progress();
  ASSERT_EQ(progress.size(), uses.size());
  ex.set_input("x", input_x().data);
  ex.run();
  for (VkEvent e : progress) EXPECT_EQ(vkGetEventStatus(rt->context().device(), e), VK_EVENT_SET);

  // Forget that they ran, so that only the events can keep them from compiling.
  for (const auto& f : std::filesystem::directory_iterator(dir_))
    if (f.path().filename().string().rfind("compiled-kernels-", 0) == 0) std::filesystem::remove(f.path());
  prewarm::Prewarmer w(rt->context());
  w.warm(uses, progress);
  w.wait_idle();
  EXPECT_EQ(w.skipped(), uses.size()) << "every kernel was reached, the first included";
  EXPECT_EQ(w.compiled(), 0u);
  for (const auto& m : w.take_validation_messages()) ADD_FAILURE() << "compile process: " << m;
  w.forget(progress);
}

TEST_F(PrewarmTest, TheProcessMayExitWhileAKernelCompiles) {
  // A caller that never destroys its runtime (a C caller that does not close its
  // calibrator) and exits while kernels compile cold: the compiles are another
  // process's, so exit() destroys nothing under them. When they ran on a second device
  // in this process, this crashed (SIGSEGV in LLVM, or "LLVM ERROR: Cannot select").
  // Exits 300-900 ms in (with the compiles in this process, the first compile
  // under way at exit was what crashed), and 30 ms after the first kernel is done
  // (the next one then under way, however fast the machine).
  GTEST_FLAG_SET(death_test_style, "threadsafe");
  struct Exit {
    int ms;
    size_t done;
  };
  for (const Exit e : {Exit{300, 0}, Exit{500, 0}, Exit{700, 0}, Exit{900, 0}, Exit{30, 1}}) {
    EXPECT_EXIT(
        {
          setenv("MESA_SHADER_CACHE_DIR", (dir_ / "mesa").c_str(), 1);
          Runtime* rt = runtime_with_cache(dir_ / "pipelines").release();
          Graph* g = small_graph(3).release();
          Executor* ex = new Executor(*rt, *g);
          prewarm::Prewarmer* w = new prewarm::Prewarmer(rt->context());
          w->warm(ex->kernel_uses());
          for (int i = 0; i < 60000 && w->compiled() < e.done; ++i)
            std::this_thread::sleep_for(std::chrono::milliseconds(1));
          std::this_thread::sleep_for(std::chrono::milliseconds(e.ms));
          std::exit(w->compiled() < ex->kernel_uses().size() ? 0 : 3);  // 3: nothing was left under way
        },
        ::testing::ExitedWithCode(0), "")
        << "exit " << e.ms << " ms after " << e.done << " kernels compiled";
  }
}

TEST_F(PrewarmTest, WithoutAWorkingCompileProgramItWarmsNothingAndSaysWhy) {
  auto rt = runtime_with_cache(dir_);
  auto g = small_graph(1);
  Executor ex(*rt, *g);
  const auto uses = ex.kernel_uses();
  // one that answers like the program, from another build's shaders
  const std::string other = (dir_ / "other-build").string();
  {
    std::ofstream f(other);
    f << "#!/bin/sh\necho ready 0\nexec cat >/dev/null\n";
  }
  std::filesystem::permissions(other, std::filesystem::perms::owner_all);
  struct Case {
    std::string program;
    const char* says;
  };
  for (const Case& c : {Case{"/nonexistent/diffcalib-prewarm", "no diffcalib-prewarm program found"},
                        Case{"/bin/false", "ended without an answer"}, Case{other, "holds other shaders"}}) {
    setenv("DIFFCALIB_PREWARM_PROGRAM", c.program.c_str(), 1);
    prewarm::Prewarmer w(rt->context());
    w.warm(uses);
    w.wait_idle();
    EXPECT_EQ(w.compiled(), 0u) << c.program;
    EXPECT_NE(w.failure().find(c.says), std::string::npos) << c.program << ": " << w.failure();
    w.warm(uses);  // once failed, it takes no more work
    w.wait_idle();
    EXPECT_EQ(w.compiled(), 0u) << c.program;
  }
  setenv("DIFFCALIB_PREWARM_PROGRAM", "/nonexistent/diffcalib-prewarm", 1);
  EXPECT_EQ(prewarm::Prewarmer::program_path(), "");
  EXPECT_FALSE(prewarm::Prewarmer::wanted(rt->context())) << "no program, no Prewarmer";
  unsetenv("DIFFCALIB_PREWARM_PROGRAM");
  EXPECT_NE(prewarm::Prewarmer::program_path(), "") << "the build tree's";
}

TEST_F(PrewarmTest, OnlyWhereTheDriverCompilesAtFirstDispatchUnlessTold) {
  auto rt = runtime_with_cache(dir_);
  unsetenv("DIFFCALIB_PREWARM");
  const bool lavapipe = rt->context().info().driver_id == VK_DRIVER_ID_MESA_LLVMPIPE;
  EXPECT_EQ(prewarm::Prewarmer::wanted(rt->context()), lavapipe && std::thread::hardware_concurrency() >= 2);
  setenv("DIFFCALIB_PREWARM", "1", 1);
  EXPECT_TRUE(prewarm::Prewarmer::wanted(rt->context()));
  setenv("DIFFCALIB_PREWARM", "0", 1);
  EXPECT_FALSE(prewarm::Prewarmer::wanted(rt->context()));
  unsetenv("DIFFCALIB_PREWARM");
  RuntimeOptions o;
  o.context.cache_dir.assign(1, '-');
  Runtime uncached(o);
  EXPECT_FALSE(prewarm::Prewarmer::wanted(uncached.context())) << "without a cache folder a warm start would redo it";
  EXPECT_EQ(uncached.warmer(), nullptr);
}
