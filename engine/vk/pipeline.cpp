#include "engine/vk/pipeline.h"

#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>

#include "engine/error.h"
#include "engine/vk/context.h"
#include "engine/vk/shader_registry.h"

namespace diffcalib::vk {

namespace {

struct CacheHeader {  // the header every VkPipelineCache blob starts with
  uint32_t length, version, vendor, device;
  uint8_t uuid[VK_UUID_SIZE];
};

}  // namespace

PipelineCache::PipelineCache(Context& ctx) : ctx_(ctx) {
  std::vector<char> blob;
  if (!ctx_.cache_dir().empty()) {
    std::ifstream f(cache_path(), std::ios::binary);
    if (f) blob.assign(std::istreambuf_iterator<char>(f), {});
  }
  // Only hand the driver a blob made by this very device and driver build.
  if (blob.size() >= sizeof(CacheHeader)) {
    CacheHeader h;
    std::memcpy(&h, blob.data(), sizeof h);
    VkPhysicalDeviceProperties p;
    vkGetPhysicalDeviceProperties(ctx_.physical_device(), &p);
    bool ok = h.length >= sizeof h && h.version == VK_PIPELINE_CACHE_HEADER_VERSION_ONE &&
              h.vendor == p.vendorID && h.device == p.deviceID &&
              std::memcmp(h.uuid, p.pipelineCacheUUID, VK_UUID_SIZE) == 0;
    if (!ok) blob.clear();
  } else {
    blob.clear();
  }
  VkPipelineCacheCreateInfo ci{VK_STRUCTURE_TYPE_PIPELINE_CACHE_CREATE_INFO};
  ci.initialDataSize = blob.size();
  ci.pInitialData = blob.empty() ? nullptr : blob.data();
  if (vkCreatePipelineCache(ctx_.device(), &ci, nullptr, &cache_) != VK_SUCCESS) {
    ci.initialDataSize = 0;
    ci.pInitialData = nullptr;
    check_vk(vkCreatePipelineCache(ctx_.device(), &ci, nullptr, &cache_), "vkCreatePipelineCache");
  }
}

PipelineCache::~PipelineCache() {
  stop_workers();
  try {
    save();
  } catch (...) {
    // A cache that cannot be written only costs time on the next start.
  }
  VkDevice d = ctx_.device();
  for (auto& [key, p] : pipelines_) {
    try {
      vkDestroyPipeline(d, p->handle(), nullptr);
    } catch (...) {
      // its compile failed: there is nothing to destroy
    }
  }
  for (auto m : modules_) vkDestroyShaderModule(d, m, nullptr);
  for (auto& [n, l] : layouts_) vkDestroyPipelineLayout(d, l, nullptr);
  for (auto& [n, l] : set_layouts_) vkDestroyDescriptorSetLayout(d, l, nullptr);
  if (cache_) vkDestroyPipelineCache(d, cache_, nullptr);
}

std::string PipelineCache::cache_path() const {
  return ctx_.cache_dir() + "/pipelines-" + ctx_.pipeline_cache_uuid_hex() + ".bin";
}

void PipelineCache::compile_later(std::packaged_task<VkPipeline()> job) {
  std::lock_guard guard(jobs_mutex_);
  if (workers_.empty()) {
    const unsigned n = std::clamp(std::thread::hardware_concurrency(), 1u, 8u);
    for (unsigned i = 0; i < n; ++i)
      workers_.emplace_back([this] {
        std::unique_lock lock(jobs_mutex_);
        for (;;) {
          jobs_cv_.wait(lock, [this] { return stopping_ || !jobs_.empty(); });
          if (jobs_.empty()) return;  // stopping, and every queued compile done
          std::packaged_task<VkPipeline()> next = std::move(jobs_.front());
          jobs_.pop_front();
          ++jobs_running_;
          lock.unlock();
          next();  // its error goes to the pipeline's future
          lock.lock();
          if (--jobs_running_ == 0 && jobs_.empty()) idle_cv_.notify_all();
        }
      });
  }
  jobs_.push_back(std::move(job));
  jobs_cv_.notify_one();
}

void PipelineCache::wait_for_compiles() {
  std::unique_lock lock(jobs_mutex_);
  idle_cv_.wait(lock, [this] { return jobs_.empty() && jobs_running_ == 0; });
}

void PipelineCache::stop_workers() {
  {
    std::lock_guard lock(jobs_mutex_);
    stopping_ = true;
  }
  jobs_cv_.notify_all();
  for (std::thread& t : workers_) t.join();
  workers_.clear();
}

void PipelineCache::save() {
  wait_for_compiles();
  std::lock_guard lock(mutex_);
  if (!dirty_ || ctx_.cache_dir().empty()) return;
  size_t n = 0;
  check_vk(vkGetPipelineCacheData(ctx_.device(), cache_, &n, nullptr), "vkGetPipelineCacheData");
  std::vector<char> blob(n);
  check_vk(vkGetPipelineCacheData(ctx_.device(), cache_, &n, blob.data()), "vkGetPipelineCacheData");
  std::error_code ec;
  std::filesystem::create_directories(ctx_.cache_dir(), ec);
  // Another process may be writing the same file: each writes its own temporary
  // file and renames it over the cache, which replaces it atomically.
  std::string path = cache_path();
  std::string tmp = path + ".tmp." + std::to_string(::getpid()) + "." +
                    std::to_string(reinterpret_cast<uintptr_t>(this) & 0xffff);
  {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    if (!f) return;
    f.write(blob.data(), static_cast<std::streamsize>(n));
    if (!f) {
      std::filesystem::remove(tmp, ec);
      return;
    }
  }
  std::filesystem::rename(tmp, path, ec);
  if (ec) std::filesystem::remove(tmp, ec);
  dirty_ = false;
}

const char* variant_name(Output o) {
  switch (o) {
    case Output::texel_f32: return "f32";
    case Output::texel_f16: return "f16";
    case Output::storage_f32: return "f32s";
    case Output::storage_f16: return "f16s";
  }
  return "?";
}

VkDescriptorSetLayout PipelineCache::set_layout(int inputs, bool storage_output) {
  const std::pair key{inputs, storage_output};
  if (auto it = set_layouts_.find(key); it != set_layouts_.end()) return it->second;
  std::vector<VkDescriptorSetLayoutBinding> b(inputs + 1);
  for (int i = 0; i <= inputs; ++i) {
    b[i].binding = static_cast<uint32_t>(i);
    b[i].descriptorType = i < inputs        ? VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER
                          : storage_output ? VK_DESCRIPTOR_TYPE_STORAGE_BUFFER
                                           : VK_DESCRIPTOR_TYPE_STORAGE_TEXEL_BUFFER;
    b[i].descriptorCount = 1;
    b[i].stageFlags = VK_SHADER_STAGE_COMPUTE_BIT;
  }
  VkDescriptorSetLayoutCreateInfo ci{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO};
  ci.bindingCount = static_cast<uint32_t>(b.size());
  ci.pBindings = b.data();
  VkDescriptorSetLayout layout;
  check_vk(vkCreateDescriptorSetLayout(ctx_.device(), &ci, nullptr, &layout), "vkCreateDescriptorSetLayout");
  set_layouts_[key] = layout;

  VkPushConstantRange range{VK_SHADER_STAGE_COMPUTE_BIT, 0, kPushConstantBytes};
  VkPipelineLayoutCreateInfo li{VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO};
  li.setLayoutCount = 1;
  li.pSetLayouts = &layout;
  li.pushConstantRangeCount = 1;
  li.pPushConstantRanges = &range;
  VkPipelineLayout pl;
  check_vk(vkCreatePipelineLayout(ctx_.device(), &li, nullptr, &pl), "vkCreatePipelineLayout");
  layouts_[key] = pl;
  return layout;
}

const Pipeline& PipelineCache::get(const std::string& shader, Output output, int inputs,
                                   std::span<const uint32_t> spec) {
  std::lock_guard lock(mutex_);
  auto key = std::make_tuple(shader, output, inputs, std::vector<uint32_t>(spec.begin(), spec.end()));
  if (auto it = pipelines_.find(key); it != pipelines_.end()) return *it->second;

  VkShaderModule module = VK_NULL_HANDLE;
  if (auto it = module_by_name_.find({shader, output}); it != module_by_name_.end()) {
    module = it->second;
  } else {
    const EmbeddedShader* found = find_embedded_shader(shader, variant_name(output));
    check(found != nullptr, "no embedded shader named '", shader, "'");
    VkShaderModuleCreateInfo mi{VK_STRUCTURE_TYPE_SHADER_MODULE_CREATE_INFO};
    mi.codeSize = found->words * sizeof(uint32_t);
    mi.pCode = found->code;
    check_vk(vkCreateShaderModule(ctx_.device(), &mi, nullptr, &module), "vkCreateShaderModule");
    modules_.push_back(module);
    module_by_name_[{shader, output}] = module;
  }

  auto p = std::make_unique<Pipeline>();
  p->name = shader;
  p->output = output;
  p->inputs = inputs;
  p->spec.assign(spec.begin(), spec.end());
  p->set_layout = set_layout(inputs, is_storage(output));
  p->layout = layouts_.at({inputs, is_storage(output)});

  // The compile reads the shader module and layout, which live as long as the cache,
  // and its own copy of the constants.
  std::packaged_task<VkPipeline()> compile([device = ctx_.device(), cache = cache_, module, layout = p->layout,
                                            shader, values = std::vector<uint32_t>(spec.begin(), spec.end())] {
    std::vector<VkSpecializationMapEntry> entries(values.size());
    for (size_t i = 0; i < values.size(); ++i)
      entries[i] = {static_cast<uint32_t>(i), static_cast<uint32_t>(i * sizeof(uint32_t)), sizeof(uint32_t)};
    VkSpecializationInfo si{static_cast<uint32_t>(entries.size()), entries.data(),
                            values.size() * sizeof(uint32_t), values.data()};
    VkComputePipelineCreateInfo ci{VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO};
    ci.stage = {VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO};
    ci.stage.stage = VK_SHADER_STAGE_COMPUTE_BIT;
    ci.stage.module = module;
    ci.stage.pName = "main";
    ci.stage.pSpecializationInfo = values.empty() ? nullptr : &si;
    ci.layout = layout;
    VkPipeline pipeline = VK_NULL_HANDLE;
    // Pipeline caches are internally synchronised (no EXTERNALLY_SYNCHRONIZED flag).
    check_vk(vkCreateComputePipelines(device, cache, 1, &ci, nullptr, &pipeline),
             ("vkCreateComputePipelines(" + shader + ")").c_str());
    return pipeline;
  });
  p->compiled = compile.get_future().share();
  compile_later(std::move(compile));
  dirty_ = true;
  const Pipeline& ref = *p;
  pipelines_[key] = std::move(p);
  return ref;
}

bool PipelineCache::made(const std::string& shader) {
  std::lock_guard lock(mutex_);
  for (const auto& [key, pipeline] : pipelines_)
    if (std::get<0>(key) == shader) return true;
  return false;
}

}  // namespace diffcalib::vk
