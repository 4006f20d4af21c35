// `diffcalib info`: the Vulkan devices and what the engine will use of them.
#include <cstdio>

#include "apps/commands.h"
#include "engine/runtime.h"

namespace diffcalib::app {

namespace {

const char* type_name(VkPhysicalDeviceType t) {
  switch (t) {
    case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: return "discrete GPU";
    case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: return "integrated GPU";
    case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: return "virtual GPU";
    case VK_PHYSICAL_DEVICE_TYPE_CPU: return "CPU";
    default: return "other";
  }
}

struct InfoOptions {
  std::string device;
};

void run_info(const InfoOptions& o) {
  std::printf("Vulkan devices:\n");
  for (const auto& d : vk::Context::list_devices())
    std::printf("  %u: %s (%s, %.1f GiB device-local)\n", d.index, d.name.c_str(), type_name(d.type),
                static_cast<double>(d.device_local_bytes) / (1 << 30));
  vk::ContextOptions co;
  co.device = o.device;
  vk::Context ctx(co);
  const auto& l = ctx.limits();
  std::printf("selected: %u: %s\n", ctx.info().index, ctx.info().name.c_str());
  std::printf("  per-binding elements %llu, storage-buffer range %llu MiB, largest allocation %llu MiB\n",
              static_cast<unsigned long long>(l.max_texel_buffer_elements),
              static_cast<unsigned long long>(l.max_storage_buffer_range >> 20),
              static_cast<unsigned long long>(l.max_allocation_size >> 20));
  std::printf("  shared memory %u KiB, subgroup %u, fp16 arithmetic %s, fp16 texel read/write %s/%s, timestamps %s\n",
              l.max_shared_memory >> 10, l.subgroup_size, l.float16_arithmetic ? "yes" : "no",
              l.r16f_texel_read ? "yes" : "no", l.r16f_texel_write ? "yes" : "no", l.timestamps ? "yes" : "no");
  std::printf("  kernels: %s\n", ctx.cpu_kernels() ? "CPU-device variants (8x8 register blocks, no shared memory)"
                                              : "GPU variants (4x4 register blocks, 16x16 workgroups)");
}

}  // namespace

void add_info_command(CLI::App& app) {
  auto opts = std::make_shared<InfoOptions>();
  CLI::App* cmd = app.add_subcommand("info", "Vulkan devices and engine capabilities");
  cmd->add_option("--device", opts->device, "device index or name substring (default: DIFFCALIB_DEVICE, then best)");
  cmd->callback([opts] { run_info(*opts); });
}

}  // namespace diffcalib::app
