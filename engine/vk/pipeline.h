// Compute pipelines from the embedded SPIR-V, keyed by shader, output format,
// input count and specialization constants; backed by an on-disk VkPipelineCache.
// The driver compiles each new pipeline on one of a few worker threads while the
// caller goes on recording; Pipeline::handle() waits for it.
//
// Binding convention shared by every shader: bindings 0..n-1 are the inputs as
// uniform texel buffers (samplerBuffer, R32F or R16F views), binding n is the
// output: a storage texel buffer (imageBuffer) or, in the "storage" variants, a
// storage buffer (shaders/common.glsl). Parameters are push constants.
#pragma once
#include <vulkan/vulkan.h>

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <future>
#include <map>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

namespace diffcalib::vk {

class Context;

// The output binding a shader variant writes: its SPIR-V variant in the registry.
enum class Output { texel_f32, texel_f16, storage_f32, storage_f16 };
const char* variant_name(Output o);  // "f32", "f16", "f32s", "f16s"
inline bool is_storage(Output o) { return o == Output::storage_f32 || o == Output::storage_f16; }

struct Pipeline {
  std::string name;  // the shader
  Output output = Output::texel_f32;
  int inputs = 0;
  std::vector<uint32_t> spec;  // specialization constants 0, 1, ...
  VkPipelineLayout layout = VK_NULL_HANDLE;
  VkDescriptorSetLayout set_layout = VK_NULL_HANDLE;
  // Waits until the driver has compiled the pipeline; rethrows the compile's error.
  VkPipeline handle() const { return compiled.get(); }
  std::shared_future<VkPipeline> compiled;
};

class PipelineCache {
 public:
  explicit PipelineCache(Context& ctx);
  ~PipelineCache();
  PipelineCache(const PipelineCache&) = delete;
  PipelineCache& operator=(const PipelineCache&) = delete;

  // Thread-safe. `output` picks the shader variant (what the output binding is).
  // Returns at once: a new pipeline compiles on a worker thread (Pipeline::handle).
  const Pipeline& get(const std::string& shader, Output output, int inputs, std::span<const uint32_t> spec = {});
  // Waits for the pipelines being compiled, then writes the cache file atomically
  // (temporary file + rename); also done by the destructor.
  void save();
  size_t size() const { return pipelines_.size(); }
  // Whether a pipeline of `shader` (any variant) was made: tests check which kernels ran.
  bool made(const std::string& shader);
  static constexpr uint32_t kPushConstantBytes = 128;

 private:
  VkDescriptorSetLayout set_layout(int inputs, bool storage_output);
  std::string cache_path() const;
  // Queues a compile; starts the workers at the first one.
  void compile_later(std::packaged_task<VkPipeline()> job);
  void wait_for_compiles();
  void stop_workers();

  Context& ctx_;
  VkPipelineCache cache_ = VK_NULL_HANDLE;
  std::map<std::pair<int, bool>, VkDescriptorSetLayout> set_layouts_;
  std::map<std::pair<int, bool>, VkPipelineLayout> layouts_;
  std::map<std::tuple<std::string, Output, int, std::vector<uint32_t>>, std::unique_ptr<Pipeline>> pipelines_;
  std::vector<VkShaderModule> modules_;
  std::map<std::pair<std::string, Output>, VkShaderModule> module_by_name_;
  std::mutex mutex_;
  bool dirty_ = false;

  // Compile workers: one a core, at most 8. A driver compiles one pipeline at a
  // time per call, and a U-Net's first recording creates 30-40 of them, each slow
  // even from the driver's shader cache.
  std::vector<std::thread> workers_;
  std::deque<std::packaged_task<VkPipeline()>> jobs_;
  size_t jobs_running_ = 0;
  std::mutex jobs_mutex_;
  std::condition_variable jobs_cv_, idle_cv_;
  bool stopping_ = false;
};

}  // namespace diffcalib::vk
