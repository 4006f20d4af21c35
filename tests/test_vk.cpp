// The Vulkan layer: device choice, the sub-allocator, the pipeline cache file.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "engine/error.h"
#include "engine/vk/memory.h"
#include "engine/vk/pipeline.h"
#include "engine/vk/program.h"
#include "engine/vk/shader_registry.h"
#include "tests/testing.h"

using namespace diffcalib;
using diffcalib::testing::runtime;

TEST(Vk, ListsAtLeastOneDevice) {
  auto devices = vk::Context::list_devices();
  ASSERT_FALSE(devices.empty());
  for (const auto& d : devices) EXPECT_FALSE(d.name.empty());
}

TEST(Vk, UnknownDeviceNameIsAClearError) {
  vk::ContextOptions o;
  o.device = "no-such-device-xyz";
  try {
    vk::Context ctx(o);
    FAIL() << "expected an error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("no Vulkan device matches 'no-such-device-xyz'"), std::string::npos) << e.what();
  }
}

TEST(Vk, SelectsDeviceByIndexAndName) {
  auto devices = vk::Context::list_devices();
  vk::ContextOptions by_index;
  by_index.device.assign(1, '0');  // (assign: GCC 12 misreports literal assignment here as -Wrestrict)
  by_index.cache_dir.assign(1, '-');
  vk::Context a(by_index);
  EXPECT_EQ(a.info().index, 0u);
  vk::ContextOptions by_name;
  by_name.device.assign(devices[0].name, 0, 4);
  by_name.cache_dir.assign(1, '-');
  vk::Context b(by_name);
  EXPECT_NE(b.info().name.find(by_name.device), std::string::npos);
}

TEST(Vk, AllocatorReusesFreedRangesAndCountsPeak) {
  vk::Allocator alloc(runtime().context());
  {
    vk::Buffer a(alloc, 1000, "a"), b(alloc, 5000, "b");
    EXPECT_EQ(a.offset() % vk::Allocator::kAlignment, 0u);
    EXPECT_NE(a.offset(), b.offset());
    EXPECT_EQ(alloc.stats().in_use, 1024u + 5120u);
  }
  EXPECT_EQ(alloc.stats().in_use, 0u);
  vk::Buffer c(alloc, 6000, "c");
  EXPECT_EQ(c.offset(), 0u) << "freed neighbours must coalesce";
  EXPECT_EQ(alloc.stats().peak, 6144u);
  EXPECT_EQ(alloc.stats().reserved, 256u << 20);  // one block
}

TEST(Vk, BudgetIsEnforcedWithAClearError) {
  vk::Allocator alloc(runtime().context(), 8 << 20);
  vk::Buffer a(alloc, 6 << 20, "first");
  try {
    vk::Buffer b(alloc, 4 << 20, "second tensor");
    FAIL() << "expected out of memory";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("out of device memory: second tensor"), std::string::npos) << e.what();
  }
}

TEST(Vk, PipelineCacheIsWrittenAtomically) {
  auto dir = std::filesystem::temp_directory_path() / ("diffcalib-cache-test-" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  {
    vk::ContextOptions o;
    o.cache_dir = dir.string();
    vk::Context ctx(o);
    vk::PipelineCache pc(ctx);
    pc.get("unary", vk::Output::texel_f32, 1, std::vector<uint32_t>{1});
    pc.save();
  }
  size_t files = 0, temporaries = 0;
  for (auto& e : std::filesystem::directory_iterator(dir)) {
    ++files;
    temporaries += e.path().string().find(".tmp.") != std::string::npos;
    // what the driver returned, its header's length and version at least (lavapipe
    // stores no entries: Mesa 22 returns a 32-byte header, Mesa 26 20 bytes)
    EXPECT_GE(std::filesystem::file_size(e.path()), 16u);
  }
  EXPECT_EQ(files, 1u);
  EXPECT_EQ(temporaries, 0u);
  // A corrupt cache file is ignored, not handed to the driver.
  for (auto& e : std::filesystem::directory_iterator(dir)) std::filesystem::resize_file(e.path(), 20);
  {
    vk::ContextOptions o;
    o.cache_dir = dir.string();
    vk::Context ctx(o);
    vk::PipelineCache pc(ctx);
    EXPECT_NO_THROW(pc.get("unary", vk::Output::texel_f32, 1, std::vector<uint32_t>{1}));
  }
  std::filesystem::remove_all(dir);
}

// get() queues the driver's compile on a worker; a key asked for again, from any
// thread, gives the same pipeline, and a cache destroyed with compiles still queued
// waits for them and destroys what they made (this test only checks that it returns).
TEST(Vk, PipelineCacheCompilesOnWorkersOnePipelinePerKey) {
  vk::PipelineCache pc(runtime().context());
  const std::vector<vk::Output> outputs{vk::Output::texel_f32, vk::Output::storage_f32};
  std::vector<std::vector<const vk::Pipeline*>> seen(3);
  std::vector<std::thread> threads;
  for (size_t t = 0; t < seen.size(); ++t)
    threads.emplace_back([&, t] {
      for (vk::Output o : outputs)
        for (uint32_t mode = 0; mode < 3; ++mode) seen[t].push_back(&pc.get("unary", o, 1, std::vector<uint32_t>{mode}));
    });
  for (auto& t : threads) t.join();
  ASSERT_EQ(pc.size(), 6u);
  std::set<VkPipeline> handles;
  for (size_t i = 0; i < seen[0].size(); ++i) {
    for (size_t t = 1; t < seen.size(); ++t) EXPECT_EQ(seen[t][i], seen[0][i]) << "key " << i << ", thread " << t;
    VkPipeline h = seen[0][i]->handle();
    EXPECT_NE(h, VK_NULL_HANDLE) << "key " << i;
    handles.insert(h);
  }
  EXPECT_EQ(handles.size(), 6u) << "each key is its own pipeline";
  {
    vk::PipelineCache in_flight(runtime().context());
    for (uint32_t mode = 0; mode < 3; ++mode) in_flight.get("unary", vk::Output::texel_f16, 1, std::vector<uint32_t>{mode});
  }
}

// Program lengthens an input view by Allocator::kViewSlack where its byte size has
// bits 8-15 zero (lavapipe would otherwise compile the kernel a second time), so
// every block must hold that much past its last allocation. Here the input fills a
// block of its own (the budget squeezes the block to the tensor's 64 KiB): the
// validation layer fails the test if the lengthened view runs past the buffer, and
// the output must still be exact. Data moves through staging buffers, so the test
// runs whether or not device memory is host-visible.
class VkViews : public diffcalib::testing::VulkanTest {};

TEST_F(VkViews, InputViewsMayRunIntoTheBlocksSlack) {
  vk::Context& ctx = runtime().context();
  constexpr uint32_t n = 16384;  // 65,536 bytes: bits 8-15 zero
  constexpr VkDeviceSize bytes = n * sizeof(float);
  vk::Allocator alloc(ctx, 2 * bytes);
  vk::Buffer x(alloc, bytes, "x"), y(alloc, bytes, "y");
  ASSERT_NE(x.buffer(), y.buffer()) << "each tensor should fill a block of its own";
  vk::Buffer x_host(alloc, bytes, "x staging", true), y_host(alloc, bytes, "y staging", true);
  auto* xs = reinterpret_cast<float*>(x_host.mapped());
  for (uint32_t i = 0; i < n; ++i) xs[i] = static_cast<float>(i) - 5000.0f;
  vk::PipelineCache pipelines(ctx);
  const vk::Pipeline& scale = pipelines.get("unary", vk::Output::texel_f32, 1, std::vector<uint32_t>{0});
  vk::Program program(ctx);
  program.begin();
  program.copy(x_host.buffer(), x_host.offset(), x.buffer(), x.offset(), bytes);
  const vk::TensorBinding in{x.buffer(), x.offset(), n}, out{y.buffer(), y.offset(), n};
  struct {
    uint32_t n, x_off, y_off;
    float scale;
  } push{n, 0, 0, 2.0f};
  program.dispatch(scale, {&in, 1}, out, &push, sizeof(push), {64, 1, 1}, "scale");
  program.copy(y.buffer(), y.offset(), y_host.buffer(), y_host.offset(), bytes);
  program.end();
  program.run();
  const auto* ys = reinterpret_cast<const float*>(y_host.mapped());
  for (uint32_t i = 0; i < n; ++i) ASSERT_EQ(ys[i], 2.0f * xs[i]) << "element " << i;
}

TEST(Vk, TestsRunUnderTheValidationLayer) {
  const char* off = std::getenv("DIFFCALIB_TEST_NO_VALIDATION");
  if (off && std::string(off) == "1") return;  // explicitly disabled by the developer
  EXPECT_TRUE(runtime().context().validation_enabled());
}

// Inputs are uniform texel buffers declared as images without a sampler
// (textureBuffer). A samplerBuffer declaration compiles to OpTypeSampledImage of
// Dim Buffer, which SPIR-V 1.6 forbids and Mesa 25's lavapipe reports through the
// validation callback on every pipeline: no embedded module may contain one.
TEST(Vk, EmbeddedShadersDeclareNoSampledImages) {
  constexpr uint32_t kMagic = 0x07230203, kOpTypeSampledImage = 27;
  const auto shaders = vk::embedded_shaders();
  ASSERT_FALSE(shaders.empty());
  for (const auto& s : shaders) {
    const std::string name = std::string(s.name) + " (" + s.variant + ")";
    ASSERT_GT(s.words, 5u) << name;
    ASSERT_EQ(s.code[0], kMagic) << name;
    size_t sampled_images = 0, i = 5;  // after the header
    while (i < s.words) {
      const uint32_t count = s.code[i] >> 16, opcode = s.code[i] & 0xffffu;
      ASSERT_GT(count, 0u) << name << ": malformed instruction at word " << i;
      if (opcode == kOpTypeSampledImage) ++sampled_images;
      i += count;
    }
    EXPECT_EQ(i, s.words) << name << ": the last instruction runs past the module";
    EXPECT_EQ(sampled_images, 0u) << name;
  }
}

// GPU timestamps wrap at 2^timestampValidBits (36 on some GPUs): a pair that
// straddles the wrap still measures the ticks in between.
TEST(Vk, TimestampDifferencesSurviveTheCounterWrapping) {
  EXPECT_EQ(vk::timestamp_ticks(100, 350, 64), 250u);
  EXPECT_EQ(vk::timestamp_ticks(100, 350, 36), 250u);
  const uint64_t top36 = (1ull << 36) - 1;
  EXPECT_EQ(vk::timestamp_ticks(top36 - 9, 20, 36), 30u);  // 10 ticks to the wrap, 20 after
  EXPECT_EQ(vk::timestamp_ticks(~0ull - 4, 5, 64), 10u);
  EXPECT_EQ(vk::timestamp_ticks(7, 7, 36), 0u);
}

// The matrix units' shapes are reported exactly where the device names the
// extension: lavapipe from Mesa 26 offers them (scripts/with-newest-mesa), Mesa 22
// and 25 do not. Each shape is a real one: positive sizes, a scope, float types.
TEST(Vk, MatrixShapesAreReportedWhereTheDeviceOffersThem) {
  const vk::Context& ctx = runtime().context();
  uint32_t n = 0;
  ASSERT_EQ(vkEnumerateDeviceExtensionProperties(ctx.physical_device(), nullptr, &n, nullptr), VK_SUCCESS);
  std::vector<VkExtensionProperties> ext(n);
  ASSERT_EQ(vkEnumerateDeviceExtensionProperties(ctx.physical_device(), nullptr, &n, ext.data()), VK_SUCCESS);
  bool offered = false;
  for (const auto& e : ext) offered = offered || std::string(e.extensionName) == vk::kCooperativeMatrixExtension;
  const auto& shapes = ctx.info().matrix_shapes;
  EXPECT_EQ(!shapes.empty(), offered) << ctx.info().driver;
  for (const auto& s : shapes) {
    EXPECT_GT(s.m * s.n * s.k, 0u) << vk::describe(s);
    EXPECT_TRUE(s.scope == vk::MatrixScope::subgroup || s.scope == vk::MatrixScope::workgroup) << vk::describe(s);
    EXPECT_STRNE(vk::component_name(s.a), "?") << vk::describe(s);
  }
  if (ctx.info().driver_id == VK_DRIVER_ID_MESA_LLVMPIPE && ctx.info().mesa_major < 26) {
    EXPECT_TRUE(shapes.empty());
  }
}
