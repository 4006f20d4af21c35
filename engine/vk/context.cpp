#include "engine/vk/context.h"

#include <algorithm>
#include <bit>
#include <cctype>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include "engine/error.h"
#include "engine/vk/shader_registry.h"

namespace diffcalib::vk {

namespace {

const char* result_name(VkResult r) {
  switch (r) {
    case VK_ERROR_OUT_OF_HOST_MEMORY: return "out of host memory";
    case VK_ERROR_OUT_OF_DEVICE_MEMORY: return "out of device memory";
    case VK_ERROR_INITIALIZATION_FAILED: return "initialization failed";
    case VK_ERROR_DEVICE_LOST: return "device lost (driver reset or crash)";
    case VK_ERROR_MEMORY_MAP_FAILED: return "memory map failed";
    case VK_ERROR_LAYER_NOT_PRESENT: return "layer not present";
    case VK_ERROR_EXTENSION_NOT_PRESENT: return "extension not present";
    case VK_ERROR_FEATURE_NOT_PRESENT: return "feature not present";
    case VK_ERROR_INCOMPATIBLE_DRIVER: return "incompatible driver (no Vulkan 1.1 driver installed?)";
    case VK_ERROR_TOO_MANY_OBJECTS: return "too many objects";
    case VK_ERROR_FORMAT_NOT_SUPPORTED: return "format not supported";
    case VK_ERROR_OUT_OF_POOL_MEMORY: return "out of descriptor pool memory";
    default: return "error";
  }
}

std::string lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  return s;
}

int type_rank(VkPhysicalDeviceType t) {
  switch (t) {
    case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: return 4;
    case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: return 3;
    case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: return 2;
    case VK_PHYSICAL_DEVICE_TYPE_CPU: return 1;
    default: return 0;
  }
}

constexpr const char* kNoDeviceHelp =
    "no Vulkan device found; on Debian/Ubuntu install Mesa's CPU driver lavapipe with "
    "'apt-get install mesa-vulkan-drivers libvulkan1' (or install your GPU's Vulkan driver)";

// The Vulkan version the engine asks of the instance: 1.3 where the loader has it
// (the cooperative-matrix kernels are SPIR-V 1.6), else 1.2.
uint32_t instance_api_version() {
  uint32_t loader = VK_API_VERSION_1_0;
  if (vkEnumerateInstanceVersion(&loader) != VK_SUCCESS) loader = VK_API_VERSION_1_0;
  return loader >= VK_API_VERSION_1_3 ? VK_API_VERSION_1_3 : VK_API_VERSION_1_2;
}

VkInstance make_instance(bool validation, bool* validation_on) {
  VkApplicationInfo app{VK_STRUCTURE_TYPE_APPLICATION_INFO};
  app.pApplicationName = "diffcalib";
  app.apiVersion = instance_api_version();

  std::vector<const char*> layers;
  std::vector<const char*> extensions;
  *validation_on = false;
  if (validation) {
    uint32_t n = 0;
    vkEnumerateInstanceLayerProperties(&n, nullptr);
    std::vector<VkLayerProperties> props(n);
    vkEnumerateInstanceLayerProperties(&n, props.data());
    for (auto& p : props)
      if (std::strcmp(p.layerName, "VK_LAYER_KHRONOS_validation") == 0) *validation_on = true;
    if (!*validation_on)
      fail("validation requested but VK_LAYER_KHRONOS_validation is not installed "
           "(apt-get install vulkan-validationlayers)");
    layers.push_back("VK_LAYER_KHRONOS_validation");
    extensions.push_back(VK_EXT_DEBUG_UTILS_EXTENSION_NAME);
  }

  VkValidationFeatureEnableEXT enables[] = {VK_VALIDATION_FEATURE_ENABLE_SYNCHRONIZATION_VALIDATION_EXT};
  VkValidationFeaturesEXT features{VK_STRUCTURE_TYPE_VALIDATION_FEATURES_EXT};
  features.enabledValidationFeatureCount = 1;
  features.pEnabledValidationFeatures = enables;

  VkInstanceCreateInfo ci{VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO};
  ci.pApplicationInfo = &app;
  ci.enabledLayerCount = static_cast<uint32_t>(layers.size());
  ci.ppEnabledLayerNames = layers.data();
  ci.enabledExtensionCount = static_cast<uint32_t>(extensions.size());
  ci.ppEnabledExtensionNames = extensions.data();
  if (validation) ci.pNext = &features;
  VkInstance instance = VK_NULL_HANDLE;
  VkResult r = vkCreateInstance(&ci, nullptr, &instance);
  if (r == VK_ERROR_INCOMPATIBLE_DRIVER || r == VK_ERROR_INITIALIZATION_FAILED) throw DeviceError(kNoDeviceHelp);
  check_vk(r, "vkCreateInstance");
  return instance;
}

std::vector<VkPhysicalDevice> physical_devices(VkInstance instance) {
  uint32_t n = 0;
  check_vk(vkEnumeratePhysicalDevices(instance, &n, nullptr), "vkEnumeratePhysicalDevices");
  std::vector<VkPhysicalDevice> out(n);
  if (n) check_vk(vkEnumeratePhysicalDevices(instance, &n, out.data()), "vkEnumeratePhysicalDevices");
  return out;
}

DeviceInfo describe(VkInstance instance, VkPhysicalDevice pd, uint32_t index) {
  VkPhysicalDeviceProperties p;
  vkGetPhysicalDeviceProperties(pd, &p);
  VkPhysicalDeviceMemoryProperties m;
  vkGetPhysicalDeviceMemoryProperties(pd, &m);
  DeviceInfo info;
  info.index = index;
  info.name = p.deviceName;
  info.type = p.deviceType;
  info.api_version = p.apiVersion;
  if (p.apiVersion >= VK_API_VERSION_1_2) {
    VkPhysicalDeviceDriverProperties d{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_DRIVER_PROPERTIES};
    VkPhysicalDeviceProperties2 p2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
    p2.pNext = &d;
    vkGetPhysicalDeviceProperties2(pd, &p2);
    const std::string name(d.driverName, strnlen(d.driverName, VK_MAX_DRIVER_NAME_SIZE));
    const std::string version(d.driverInfo, strnlen(d.driverInfo, VK_MAX_DRIVER_INFO_SIZE));
    info.driver = version.empty() ? name : name.empty() ? version : name + ", " + version;
    info.driver_id = d.driverID;
    if (const size_t at = version.find("Mesa "); at != std::string::npos)
      info.mesa_major = std::atoi(version.c_str() + at + 5);
  }
  for (uint32_t i = 0; i < m.memoryHeapCount; ++i)
    if (m.memoryHeaps[i].flags & VK_MEMORY_HEAP_DEVICE_LOCAL_BIT)
      info.device_local_bytes = std::max<uint64_t>(info.device_local_bytes, m.memoryHeaps[i].size);
  info.matrix_shapes = matrix_shapes(instance, pd);
  return info;
}

bool has_compute_queue(VkPhysicalDevice pd, uint32_t* family) {
  uint32_t n = 0;
  vkGetPhysicalDeviceQueueFamilyProperties(pd, &n, nullptr);
  std::vector<VkQueueFamilyProperties> q(n);
  vkGetPhysicalDeviceQueueFamilyProperties(pd, &n, q.data());
  // Prefer a compute-only family (async compute on GPUs), else any with compute.
  int best = -1;
  for (uint32_t i = 0; i < n; ++i) {
    if (!(q[i].queueFlags & VK_QUEUE_COMPUTE_BIT)) continue;
    if (best < 0 || !(q[i].queueFlags & VK_QUEUE_GRAPHICS_BIT)) best = static_cast<int>(i);
  }
  if (best < 0) return false;
  *family = static_cast<uint32_t>(best);
  return true;
}

std::string default_cache_dir() {
  if (const char* d = std::getenv("DIFFCALIB_CACHE_DIR")) return d;
  if (const char* x = std::getenv("XDG_CACHE_HOME"); x && *x) return std::string(x) + "/diffcalib";
  if (const char* h = std::getenv("HOME"); h && *h) return std::string(h) + "/.cache/diffcalib";
  return "";
}

}  // namespace

void check_vk(VkResult result, const char* what) {
  if (result >= 0) return;
  throw DeviceError(message(what, " failed: ", result_name(result), " (VkResult ", static_cast<int>(result), ")"));
}

VKAPI_ATTR VkBool32 VKAPI_CALL on_validation_message(VkDebugUtilsMessageSeverityFlagBitsEXT severity,
                                                     VkDebugUtilsMessageTypeFlagsEXT,
                                                     const VkDebugUtilsMessengerCallbackDataEXT* data,
                                                     void* user) {
  if (severity < VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT) return VK_FALSE;
  auto* ctx = static_cast<Context*>(user);
  std::lock_guard lock(ctx->messages_mutex_);
  ctx->messages_.push_back(data->pMessage ? data->pMessage : "(no message)");
  return VK_FALSE;
}

std::vector<DeviceInfo> Context::list_devices() {
  bool unused = false;
  VkInstance instance = make_instance(false, &unused);
  std::vector<DeviceInfo> out;
  auto devices = physical_devices(instance);
  for (uint32_t i = 0; i < devices.size(); ++i) out.push_back(describe(instance, devices[i], i));
  vkDestroyInstance(instance, nullptr);
  return out;
}

Context::Context(const ContextOptions& options) {
  const char* env_validation = std::getenv("DIFFCALIB_VALIDATION");
  bool validation = options.validation || (env_validation && std::string(env_validation) == "1");
  check(options.min_offset_alignment == 0 ||
            (std::has_single_bit(options.min_offset_alignment) && options.min_offset_alignment <= 256),
        "min_offset_alignment must be a power of two up to 256, not ", options.min_offset_alignment);
  try {
    create_instance(validation);
    std::string selector = options.device;
    if (selector.empty())
      if (const char* env = std::getenv("DIFFCALIB_DEVICE")) selector = env;
    pick_device(selector);
    create_device();
  } catch (...) {
    release();
    throw;
  }
  if (options.max_binding_elements)
    limits_.max_texel_buffer_elements = std::min(limits_.max_texel_buffer_elements, options.max_binding_elements);
  if (options.min_offset_alignment) {
    limits_.min_texel_offset_alignment = std::max(limits_.min_texel_offset_alignment, options.min_offset_alignment);
    limits_.min_storage_offset_alignment = std::max(limits_.min_storage_offset_alignment, options.min_offset_alignment);
  }
  KernelOptions defaults;
  defaults.cpu = is_cpu();
  // matrix units on GPUs that offer a shape the kernels take; lavapipe's are emulated
  // and slower than its own kernels, so there only on request
  const bool built = find_embedded_shader("gemm_coopmat", "f32") != nullptr;
  defaults.coopmat = !is_cpu() && coopmat_ready_ && built;
  defaults.storage_outputs = options.storage_outputs;
  defaults.coopmat_subgroup_size = options.coopmat_subgroup_size;
  // lavapipe from Mesa 25 spends most of a compile on unrolled output rows (docs/lavapipe-kernels.md)
  defaults.row_loops = info_.driver_id == VK_DRIVER_ID_MESA_LLVMPIPE && info_.mesa_major >= 25;
  defaults.loop_limit = info_.driver_id == VK_DRIVER_ID_MESA_LLVMPIPE;
  kernels_ = kernel_options(defaults, options.kernels);
  if (kernels_.coopmat) {
    check(built, "the cooperative-matrix kernels are not in this build: its glslang could not compile them "
                 "(docs/cooperative-matrix.md)");
    check(coopmat_ready_, "device '", info_.name, "' has no matrix units the cooperative-matrix kernels can use (",
          kCooperativeMatrixExtension, " with fp16 inputs and fp32 sums, on Vulkan 1.3 with fp16 arithmetic)");
  }
  cache_dir_ = options.cache_dir.empty() ? default_cache_dir() : (options.cache_dir == "-" ? "" : options.cache_dir);
}

Context::~Context() { release(); }

void Context::release() {
  if (device_) {
    vkDeviceWaitIdle(device_);
    if (fence_) vkDestroyFence(device_, fence_, nullptr);
    vkDestroyDevice(device_, nullptr);
    device_ = VK_NULL_HANDLE;
  }
  if (messenger_) {
    auto destroy = reinterpret_cast<PFN_vkDestroyDebugUtilsMessengerEXT>(
        vkGetInstanceProcAddr(instance_, "vkDestroyDebugUtilsMessengerEXT"));
    if (destroy) destroy(instance_, messenger_, nullptr);
    messenger_ = VK_NULL_HANDLE;
  }
  if (instance_) vkDestroyInstance(instance_, nullptr);
  instance_ = VK_NULL_HANDLE;
}

void Context::create_instance(bool validation) {
  bool validation_on = false;
  instance_ = make_instance(validation, &validation_on);
  if (!validation_on) return;
  VkDebugUtilsMessengerCreateInfoEXT mi{VK_STRUCTURE_TYPE_DEBUG_UTILS_MESSENGER_CREATE_INFO_EXT};
  mi.messageSeverity = VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT | VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT;
  mi.messageType = VK_DEBUG_UTILS_MESSAGE_TYPE_GENERAL_BIT_EXT | VK_DEBUG_UTILS_MESSAGE_TYPE_VALIDATION_BIT_EXT |
                   VK_DEBUG_UTILS_MESSAGE_TYPE_PERFORMANCE_BIT_EXT;
  mi.pfnUserCallback = on_validation_message;
  mi.pUserData = this;
  auto create = reinterpret_cast<PFN_vkCreateDebugUtilsMessengerEXT>(
      vkGetInstanceProcAddr(instance_, "vkCreateDebugUtilsMessengerEXT"));
  check(create != nullptr, "validation: vkCreateDebugUtilsMessengerEXT is unavailable");
  check_vk(create(instance_, &mi, nullptr, &messenger_), "vkCreateDebugUtilsMessengerEXT");
}

void Context::pick_device(const std::string& selector) {
  auto devices = physical_devices(instance_);
  std::vector<std::pair<VkPhysicalDevice, DeviceInfo>> usable;
  for (uint32_t i = 0; i < devices.size(); ++i) {
    uint32_t family = 0;
    DeviceInfo info = describe(instance_, devices[i], i);
    if (info.api_version < VK_API_VERSION_1_1 || !has_compute_queue(devices[i], &family)) continue;
    usable.emplace_back(devices[i], info);
  }
  if (usable.empty()) throw DeviceError(kNoDeviceHelp);

  if (!selector.empty()) {
    bool numeric = std::all_of(selector.begin(), selector.end(), [](unsigned char c) { return std::isdigit(c); });
    for (auto& [pd, info] : usable) {
      bool match = numeric ? info.index == static_cast<uint32_t>(std::stoul(selector))
                           : lower(info.name).find(lower(selector)) != std::string::npos;
      if (match) {
        physical_ = pd;
        info_ = info;
        return;
      }
    }
    std::string names;
    for (auto& [pd, info] : usable) names += (names.empty() ? "" : ", ") + std::to_string(info.index) + ": " + info.name;
    fail("no Vulkan device matches '", selector, "' (available: ", names, ")");
  }
  auto best = std::max_element(usable.begin(), usable.end(), [](const auto& a, const auto& b) {
    if (type_rank(a.second.type) != type_rank(b.second.type)) return type_rank(a.second.type) < type_rank(b.second.type);
    return a.second.device_local_bytes < b.second.device_local_bytes;
  });
  physical_ = best->first;
  info_ = best->second;
}

void Context::create_device() {
  has_compute_queue(physical_, &queue_family_);
  vkGetPhysicalDeviceMemoryProperties(physical_, &memory_props_);

  VkPhysicalDeviceSubgroupProperties subgroup{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SUBGROUP_PROPERTIES};
  VkPhysicalDeviceSubgroupSizeControlProperties sizes{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SUBGROUP_SIZE_CONTROL_PROPERTIES};
  VkPhysicalDeviceProperties2 props2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
  props2.pNext = &subgroup;
  if (info_.api_version >= VK_API_VERSION_1_3) subgroup.pNext = &sizes;
  vkGetPhysicalDeviceProperties2(physical_, &props2);
  const VkPhysicalDeviceLimits& l = props2.properties.limits;
  std::memcpy(cache_uuid_, props2.properties.pipelineCacheUUID, VK_UUID_SIZE);
  limits_.max_storage_buffer_range = l.maxStorageBufferRange;
  limits_.max_texel_buffer_elements = l.maxTexelBufferElements;
  limits_.min_texel_offset_alignment = std::max<uint64_t>(l.minTexelBufferOffsetAlignment, 4);
  limits_.min_storage_offset_alignment = std::max<uint64_t>(l.minStorageBufferOffsetAlignment, 4);
  for (int i = 0; i < 3; ++i) limits_.max_workgroup_count[i] = l.maxComputeWorkGroupCount[i];
  limits_.max_shared_memory = l.maxComputeSharedMemorySize;
  limits_.max_push_constants = l.maxPushConstantsSize;
  limits_.subgroup_size = subgroup.subgroupSize;
  limits_.max_subgroup_size = std::max(subgroup.subgroupSize, sizes.maxSubgroupSize);
  limits_.timestamp_period_ns = l.timestampPeriod;

  VkPhysicalDeviceMaintenance3Properties m3{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_3_PROPERTIES};
  VkPhysicalDeviceProperties2 p2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2};
  p2.pNext = &m3;
  vkGetPhysicalDeviceProperties2(physical_, &p2);
  limits_.max_allocation_size = m3.maxMemoryAllocationSize ? m3.maxMemoryAllocationSize : (1ull << 31);

  uint32_t nq = 0;
  vkGetPhysicalDeviceQueueFamilyProperties(physical_, &nq, nullptr);
  std::vector<VkQueueFamilyProperties> qf(nq);
  vkGetPhysicalDeviceQueueFamilyProperties(physical_, &nq, qf.data());
  limits_.timestamp_valid_bits = qf[queue_family_].timestampValidBits;
  limits_.timestamps = qf[queue_family_].timestampValidBits > 0 && l.timestampComputeAndGraphics;

  VkPhysicalDeviceShaderFloat16Int8Features f16{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SHADER_FLOAT16_INT8_FEATURES};
  VkPhysicalDevice16BitStorageFeatures s16{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_16BIT_STORAGE_FEATURES};
  VkPhysicalDeviceVulkanMemoryModelFeatures memory_model{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_MEMORY_MODEL_FEATURES};
  CooperativeMatrixFeatures coopmat;
  f16.pNext = &s16;
  // (structures of Vulkan 1.2 and of the extension only where the device has them)
  const bool coopmat_offered =
      info_.api_version >= VK_API_VERSION_1_2 && kernel_matrix_shape(info_.matrix_shapes) != nullptr;
  VkPhysicalDeviceMaintenance4Features maintenance4{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_4_FEATURES};
  if (coopmat_offered) {
    s16.pNext = &memory_model;
    memory_model.pNext = &coopmat;
    if (info_.api_version >= VK_API_VERSION_1_3) coopmat.next = &maintenance4;
  }
  VkPhysicalDeviceFeatures2 features2{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2};
  features2.pNext = &f16;
  vkGetPhysicalDeviceFeatures2(physical_, &features2);
  limits_.float16_arithmetic = f16.shaderFloat16;
  limits_.storage16 = s16.storageBuffer16BitAccess;

  VkFormatProperties fp;
  vkGetPhysicalDeviceFormatProperties(physical_, VK_FORMAT_R16_SFLOAT, &fp);
  limits_.r16f_texel_read = fp.bufferFeatures & VK_FORMAT_FEATURE_UNIFORM_TEXEL_BUFFER_BIT;
  limits_.r16f_texel_write = fp.bufferFeatures & VK_FORMAT_FEATURE_STORAGE_TEXEL_BUFFER_BIT;
  vkGetPhysicalDeviceFormatProperties(physical_, VK_FORMAT_R32_SFLOAT, &fp);
  check((fp.bufferFeatures & VK_FORMAT_FEATURE_UNIFORM_TEXEL_BUFFER_BIT) &&
            (fp.bufferFeatures & VK_FORMAT_FEATURE_STORAGE_TEXEL_BUFFER_BIT),
        "device '", info_.name, "' cannot use R32_SFLOAT texel buffers, which the engine needs");

  float priority = 1.0f;
  VkDeviceQueueCreateInfo qi{VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO};
  qi.queueFamilyIndex = queue_family_;
  qi.queueCount = 1;
  qi.pQueuePriorities = &priority;

  VkPhysicalDeviceFeatures2 enabled{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2};
  enabled.features.shaderStorageImageWriteWithoutFormat = features2.features.shaderStorageImageWriteWithoutFormat;
  // fp16 outputs through storage buffers (Dispatcher::dispatch)
  VkPhysicalDevice16BitStorageFeatures enabled16{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_16BIT_STORAGE_FEATURES};
  enabled16.storageBuffer16BitAccess = s16.storageBuffer16BitAccess;
  enabled.pNext = &enabled16;
  // the cooperative-matrix kernels: the extension, fp16 arithmetic (their operands)
  // and the Vulkan memory model (which the extension's SPIR-V declares)
  // and maintenance4 (Vulkan 1.3), for workgroup sizes from specialization constants
  coopmat_ready_ = coopmat_offered && coopmat.cooperative_matrix && f16.shaderFloat16 && maintenance4.maintenance4 &&
                   memory_model.vulkanMemoryModel && info_.api_version >= VK_API_VERSION_1_3 &&
                   instance_api_version() >= VK_API_VERSION_1_3;
  VkPhysicalDeviceShaderFloat16Int8Features enabled_f16{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_SHADER_FLOAT16_INT8_FEATURES};
  VkPhysicalDeviceVulkanMemoryModelFeatures enabled_model{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_MEMORY_MODEL_FEATURES};
  CooperativeMatrixFeatures enabled_coopmat;
  VkPhysicalDeviceMaintenance4Features enabled_maintenance4{VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_MAINTENANCE_4_FEATURES};
  std::vector<const char*> device_extensions;
  if (coopmat_ready_) {
    enabled_f16.shaderFloat16 = VK_TRUE;
    enabled_model.vulkanMemoryModel = VK_TRUE;
    enabled_coopmat.cooperative_matrix = VK_TRUE;
    enabled16.pNext = &enabled_f16;
    enabled_f16.pNext = &enabled_model;
    enabled_model.pNext = &enabled_coopmat;
    enabled_maintenance4.maintenance4 = VK_TRUE;
    enabled_coopmat.next = &enabled_maintenance4;
    device_extensions.push_back(kCooperativeMatrixExtension);
  }
  VkDeviceCreateInfo ci{VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO};
  ci.pNext = &enabled;
  ci.enabledExtensionCount = static_cast<uint32_t>(device_extensions.size());
  ci.ppEnabledExtensionNames = device_extensions.data();
  ci.queueCreateInfoCount = 1;
  ci.pQueueCreateInfos = &qi;
  check_vk(vkCreateDevice(physical_, &ci, nullptr, &device_), "vkCreateDevice");
  vkGetDeviceQueue(device_, queue_family_, 0, &queue_);
  VkFenceCreateInfo fi{VK_STRUCTURE_TYPE_FENCE_CREATE_INFO};
  check_vk(vkCreateFence(device_, &fi, nullptr, &fence_), "vkCreateFence");
}

void Context::submit_and_wait(VkCommandBuffer cb) {
  std::lock_guard lock(queue_mutex_);
  VkSubmitInfo si{VK_STRUCTURE_TYPE_SUBMIT_INFO};
  si.commandBufferCount = 1;
  si.pCommandBuffers = &cb;
  check_vk(vkQueueSubmit(queue_, 1, &si, fence_), "vkQueueSubmit");
  check_vk(vkWaitForFences(device_, 1, &fence_, VK_TRUE, UINT64_MAX), "vkWaitForFences");
  check_vk(vkResetFences(device_, 1, &fence_), "vkResetFences");
}

std::string Context::pipeline_cache_uuid_hex() const {
  char hex[2 * VK_UUID_SIZE + 1];
  for (unsigned i = 0; i < VK_UUID_SIZE; ++i) std::snprintf(hex + 2 * i, 3, "%02x", cache_uuid_[i]);
  return hex;
}

std::vector<std::string> Context::take_validation_messages() {
  std::lock_guard lock(messages_mutex_);
  return std::exchange(messages_, {});
}

}  // namespace diffcalib::vk
