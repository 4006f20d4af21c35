// Vulkan instance, physical-device choice, logical device and compute queue.
// Everything else in engine/vk builds on one Context.
#pragma once
#include <vulkan/vulkan.h>

#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "engine/kernel_options.h"
#include "engine/vk/matrix_units.h"

namespace diffcalib::vk {

// Throws diffcalib::Error naming the call when a Vulkan result is an error.
void check_vk(VkResult result, const char* what);

struct DeviceInfo {
  uint32_t index = 0;
  std::string name;
  VkPhysicalDeviceType type = VK_PHYSICAL_DEVICE_TYPE_OTHER;
  uint32_t api_version = 0;
  uint64_t device_local_bytes = 0;
  // The driver's name and version string (VkPhysicalDeviceDriverProperties, Vulkan
  // 1.2), e.g. "llvmpipe, Mesa 22.3.6 (LLVM 15.0.6)"; empty on 1.0 / 1.1 devices.
  std::string driver;
  VkDriverId driver_id = static_cast<VkDriverId>(0);  // 0 where the device does not say
  int mesa_major = 0;  // Mesa drivers: the major version in the driver string (lavapipe's driverVersion is 1)
  // The matrix units' shapes (VK_KHR_cooperative_matrix); empty where there are none.
  std::vector<MatrixShape> matrix_shapes;
};

struct ContextOptions {
  // Index or case-insensitive name substring; empty means DIFFCALIB_DEVICE, then
  // the best device (discrete > integrated > virtual > CPU).
  std::string device;
  // Enables VK_LAYER_KHRONOS_validation with synchronization validation; messages
  // are collected (see Context::validation_messages). DIFFCALIB_VALIDATION=1 also enables it.
  bool validation = false;
  // Kernel variants: "cpu" (register-blocked, no shared memory), "gpu" (shared-memory
  // reductions, smaller blocks) or empty for the device's own kind (or DIFFCALIB_KERNELS).
  std::string kernels;
  // KernelOptions::coopmat_subgroup_size (tests).
  int coopmat_subgroup_size = 0;
  // Overrides the per-binding element limit (tests use it to exercise split dispatches).
  uint64_t max_binding_elements = 0;
  // Raises minTexelBufferOffsetAlignment and minStorageBufferOffsetAlignment to at
  // least this many bytes (tests use 256, the most the Vulkan spec allows, to run
  // lavapipe's 16 as strictly as any GPU could be).
  uint64_t min_offset_alignment = 0;
  // Outputs bound as storage buffers where they fit maxStorageBufferRange (see
  // Dispatcher::dispatch); false: always storage texel buffers (KernelOptions).
  bool storage_outputs = true;
  // Where pipelines are cached; empty: $DIFFCALIB_CACHE_DIR, $XDG_CACHE_HOME/diffcalib, ~/.cache/diffcalib.
  // "-" disables the on-disk cache.
  std::string cache_dir;
};

struct DeviceLimits {
  uint64_t max_storage_buffer_range = 0;
  uint64_t max_texel_buffer_elements = 0;  // per binding, possibly lowered by options
  uint64_t min_texel_offset_alignment = 16;
  uint64_t min_storage_offset_alignment = 16;
  uint64_t max_allocation_size = 0;
  uint32_t max_workgroup_count[3] = {};
  uint32_t max_shared_memory = 0;
  uint32_t subgroup_size = 1;
  uint32_t max_subgroup_size = 1;  // where SPIR-V 1.6 lets subgroup sizes vary (Vulkan 1.3), their largest
  uint32_t max_push_constants = 128;
  float timestamp_period_ns = 1.0f;
  uint32_t timestamp_valid_bits = 64;  // of the compute queue: ticks wrap at 2^bits (36 on some GPUs)
  bool timestamps = false;
  bool float16_arithmetic = false;
  bool storage16 = false;
  bool r16f_texel_read = false;
  bool r16f_texel_write = false;
};

class Context {
 public:
  explicit Context(const ContextOptions& options = {});
  ~Context();
  Context(const Context&) = delete;
  Context& operator=(const Context&) = delete;

  static std::vector<DeviceInfo> list_devices();

  VkInstance instance() const { return instance_; }
  VkPhysicalDevice physical_device() const { return physical_; }
  VkDevice device() const { return device_; }
  VkQueue queue() const { return queue_; }
  uint32_t queue_family() const { return queue_family_; }
  const DeviceInfo& info() const { return info_; }
  const DeviceLimits& limits() const { return limits_; }
  const VkPhysicalDeviceMemoryProperties& memory_properties() const { return memory_props_; }
  bool is_cpu() const { return info_.type == VK_PHYSICAL_DEVICE_TYPE_CPU; }
  // The kernel forms ops take on this device: its defaults with the environment's
  // overrides (engine/kernel_options.h), read once here.
  const KernelOptions& kernels() const { return kernels_; }
  bool cpu_kernels() const { return kernels_.cpu; }
  bool storage_outputs() const { return kernels_.storage_outputs; }
  bool row_loops() const { return kernels_.row_loops; }
  // The matrix units' shape the cooperative-matrix kernels use (kernel_matrix_shape),
  // or null where the device has none they can use.
  const MatrixShape* matrix_shape() const {
    return coopmat_ready_ ? kernel_matrix_shape(info_.matrix_shapes) : nullptr;
  }
  const std::string& cache_dir() const { return cache_dir_; }
  const uint8_t* pipeline_cache_uuid() const { return cache_uuid_; }
  // The same in hex, for names of files in cache_dir() that only this driver build may read.
  std::string pipeline_cache_uuid_hex() const;

  // Submits one command buffer and waits for it. Thread-safe (queue access is serialised).
  void submit_and_wait(VkCommandBuffer cb);

  // Validation messages (warnings and errors) seen since the last call; clears them.
  std::vector<std::string> take_validation_messages();
  bool validation_enabled() const { return messenger_ != VK_NULL_HANDLE; }

 private:
  void create_instance(bool validation);
  void pick_device(const std::string& selector);
  void create_device();
  void release();

  VkInstance instance_ = VK_NULL_HANDLE;
  VkDebugUtilsMessengerEXT messenger_ = VK_NULL_HANDLE;
  VkPhysicalDevice physical_ = VK_NULL_HANDLE;
  VkDevice device_ = VK_NULL_HANDLE;
  VkQueue queue_ = VK_NULL_HANDLE;
  VkFence fence_ = VK_NULL_HANDLE;
  uint32_t queue_family_ = 0;
  DeviceInfo info_;
  DeviceLimits limits_;
  VkPhysicalDeviceMemoryProperties memory_props_{};
  uint8_t cache_uuid_[VK_UUID_SIZE] = {};
  std::string cache_dir_;
  KernelOptions kernels_;
  bool coopmat_ready_ = false;  // the extension and the features it needs are enabled
  std::mutex queue_mutex_;
  std::mutex messages_mutex_;
  std::vector<std::string> messages_;
  friend VKAPI_ATTR VkBool32 VKAPI_CALL on_validation_message(
      VkDebugUtilsMessageSeverityFlagBitsEXT, VkDebugUtilsMessageTypeFlagsEXT,
      const VkDebugUtilsMessengerCallbackDataEXT*, void*);
};

}  // namespace diffcalib::vk
