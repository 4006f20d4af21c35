// Compute pipelines from the embedded SPIR-V, keyed by shader, output format,
// input count and specialization constants; backed by an on-disk VkPipelineCache.
//
// Binding convention shared by every shader: bindings 0..n-1 are the inputs as
// uniform texel buffers (samplerBuffer, R32F or R16F views), binding n is the
// output: a storage texel buffer (imageBuffer) or, in the "storage" variants, a
// storage buffer (shaders/common.glsl). Parameters are push constants.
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

// The output binding a shader variant writes: its SPIR-V variant in the registry.
enum class Output { texel_f32, texel_f16, storage_f32, storage_f16 };
const char* variant_name(Output o);  // "f32", "f16", "f32s", "f16s"
inline bool is_storage(Output o) { return o == Output::storage_f32 || o == Output::storage_f16; }

class PipelineCache {
 public:
  explicit PipelineCache(Context& ctx);
  ~PipelineCache();
  PipelineCache(const PipelineCache&) = delete;
  PipelineCache& operator=(const PipelineCache&) = delete;

  // Thread-safe. `output` picks the shader variant (what the output binding is).
  const Pipeline& get(const std::string& shader, Output output, int inputs, std::span<const uint32_t> spec = {});
  // Writes the cache file atomically (temporary file + rename); also done by the destructor.
  void save();
  size_t size() const { return pipelines_.size(); }
  static constexpr uint32_t kPushConstantBytes = 128;

 private:
  VkDescriptorSetLayout set_layout(int inputs, bool storage_output);
  std::string cache_path() const;

  Context& ctx_;
  VkPipelineCache cache_ = VK_NULL_HANDLE;
  std::map<std::pair<int, bool>, VkDescriptorSetLayout> set_layouts_;
  std::map<std::pair<int, bool>, VkPipelineLayout> layouts_;
  std::map<std::tuple<std::string, Output, int, std::vector<uint32_t>>, std::unique_ptr<Pipeline>> pipelines_;
  std::vector<VkShaderModule> modules_;
  std::map<std::pair<std::string, Output>, VkShaderModule> module_by_name_;
  std::mutex mutex_;
  bool dirty_ = false;
};

}  // namespace diffcalib::vk
