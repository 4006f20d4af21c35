// Compute pipelines from the embedded SPIR-V, keyed by shader, output format,
// input count and specialization constants; backed by an on-disk VkPipelineCache.
//
// Binding convention shared by every shader: bindings 0..n-1 are the inputs as
// uniform texel buffers (samplerBuffer, R32F or R16F views), binding n is the
// output as a storage texel buffer (imageBuffer). Parameters are push constants.
#pragma once
#include <vulkan/vulkan.h>

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <tuple>
#include <vector>

namespace diffcalib::vk {

class Context;

struct Pipeline {
  std::string name;
  int inputs = 0;
  VkPipeline pipeline = VK_NULL_HANDLE;
  VkPipelineLayout layout = VK_NULL_HANDLE;
  VkDescriptorSetLayout set_layout = VK_NULL_HANDLE;
};

class PipelineCache {
 public:
  explicit PipelineCache(Context& ctx);
  ~PipelineCache();
  PipelineCache(const PipelineCache&) = delete;
  PipelineCache& operator=(const PipelineCache&) = delete;

  // Thread-safe. `f16_output` picks the shader variant that writes R16F.
  const Pipeline& get(const std::string& shader, bool f16_output, int inputs, std::span<const uint32_t> spec = {});
  // Writes the cache file atomically (temporary file + rename); also done by the destructor.
  void save();
  size_t size() const { return pipelines_.size(); }
  static constexpr uint32_t kPushConstantBytes = 128;

 private:
  VkDescriptorSetLayout set_layout(int inputs);
  std::string cache_path() const;

  Context& ctx_;
  VkPipelineCache cache_ = VK_NULL_HANDLE;
  std::map<int, VkDescriptorSetLayout> set_layouts_;
  std::map<int, VkPipelineLayout> layouts_;
  std::map<std::tuple<std::string, bool, int, std::vector<uint32_t>>, std::unique_ptr<Pipeline>> pipelines_;
  std::vector<VkShaderModule> modules_;
  std::map<std::pair<std::string, bool>, VkShaderModule> module_by_name_;
  std::mutex mutex_;
  bool dirty_ = false;
};

}  // namespace diffcalib::vk
