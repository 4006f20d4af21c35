// The compile process's side: a second device that creates and dispatches each
// kernel it is sent with no workgroups, so that lavapipe compiles it into Mesa's
// shader cache.
#include "engine/prewarm/prewarmer.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/prctl.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <utility>

#include "engine/error.h"
#include "engine/vk/context.h"
#include "engine/vk/pipeline.h"
#include "engine/vk/shader_registry.h"

#include "engine/prewarm/protocol.h"

namespace diffcalib::prewarm {

using namespace vk;

namespace {

// The compile process's device and a few objects on it.
struct SecondDevice {
  Context ctx;
  PipelineCache pipelines;
  VkBuffer buffer = VK_NULL_HANDLE;
  VkDeviceMemory memory = VK_NULL_HANDLE;
  VkDescriptorPool descriptors = VK_NULL_HANDLE;
  VkCommandPool commands = VK_NULL_HANDLE;
  VkCommandBuffer cb = VK_NULL_HANDLE;

  explicit SecondDevice(const ContextOptions& o) : ctx(o), pipelines(ctx) {
    VkDevice d = ctx.device();
    VkBufferCreateInfo bi{VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO};
    bi.size = kBufferBytes;
    bi.usage = VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_UNIFORM_TEXEL_BUFFER_BIT |
               VK_BUFFER_USAGE_STORAGE_TEXEL_BUFFER_BIT;
    check_vk(vkCreateBuffer(d, &bi, nullptr, &buffer), "vkCreateBuffer");
    VkMemoryRequirements req;
    vkGetBufferMemoryRequirements(d, buffer, &req);
    VkMemoryAllocateInfo ai{VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO};
    ai.allocationSize = req.size;
    ai.memoryTypeIndex = UINT32_MAX;
    for (uint32_t i = 0; i < ctx.memory_properties().memoryTypeCount; ++i)
      if (req.memoryTypeBits & (1u << i)) {
        ai.memoryTypeIndex = i;
        break;
      }
    check(ai.memoryTypeIndex != UINT32_MAX, "no memory type for a buffer");
    check_vk(vkAllocateMemory(d, &ai, nullptr, &memory), "vkAllocateMemory");
    check_vk(vkBindBufferMemory(d, buffer, memory, 0), "vkBindBufferMemory");

    const VkDescriptorPoolSize sizes[] = {{VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER, 16},
                                          {VK_DESCRIPTOR_TYPE_STORAGE_TEXEL_BUFFER, 1},
                                          {VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, 1}};
    VkDescriptorPoolCreateInfo pi{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
    pi.maxSets = 1;
    pi.poolSizeCount = 3;
    pi.pPoolSizes = sizes;
    check_vk(vkCreateDescriptorPool(d, &pi, nullptr, &descriptors), "vkCreateDescriptorPool");
    VkCommandPoolCreateInfo ci{VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO};
    ci.flags = VK_COMMAND_POOL_CREATE_RESET_COMMAND_BUFFER_BIT;
    ci.queueFamilyIndex = ctx.queue_family();
    check_vk(vkCreateCommandPool(d, &ci, nullptr, &commands), "vkCreateCommandPool");
    VkCommandBufferAllocateInfo cai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
    cai.commandPool = commands;
    cai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
    cai.commandBufferCount = 1;
    check_vk(vkAllocateCommandBuffers(d, &cai, &cb), "vkAllocateCommandBuffers");
  }

  ~SecondDevice() {
    VkDevice d = ctx.device();
    if (commands) vkDestroyCommandPool(d, commands, nullptr);
    if (descriptors) vkDestroyDescriptorPool(d, descriptors, nullptr);
    if (buffer) vkDestroyBuffer(d, buffer, nullptr);
    if (memory) vkFreeMemory(d, memory, nullptr);
  }

  // Dispatches the kernel with no workgroups, which compiles it.
  void compile(const KernelUse& u) {
    VkDevice d = ctx.device();
    const int inputs = static_cast<int>(u.bindings.size()) - 1;
    const Pipeline& p = pipelines.get(u.shader, u.output, inputs, u.spec);
    const VkPipeline handle = p.handle();

    std::vector<VkBufferView> views;
    struct ViewGuard {  // the views die with the compile, however it ends
      VkDevice d;
      std::vector<VkBufferView>& v;
      ~ViewGuard() {
        for (VkBufferView x : v) vkDestroyBufferView(d, x, nullptr);
      }
    } guard{d, views};
    check_vk(vkResetDescriptorPool(d, descriptors, 0), "vkResetDescriptorPool");
    VkDescriptorSetAllocateInfo ai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
    ai.descriptorPool = descriptors;
    ai.descriptorSetCount = 1;
    ai.pSetLayouts = &p.set_layout;
    VkDescriptorSet set;
    check_vk(vkAllocateDescriptorSets(d, &ai, &set), "vkAllocateDescriptorSets");

    views.reserve(u.bindings.size());
    std::vector<VkWriteDescriptorSet> writes(u.bindings.size(), {VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET});
    const VkDescriptorBufferInfo storage{buffer, 0, 256};
    for (size_t i = 0; i < u.bindings.size(); ++i) {
      const bool input = static_cast<int>(i) < inputs;
      writes[i].dstSet = set;
      writes[i].dstBinding = static_cast<uint32_t>(i);
      writes[i].descriptorCount = 1;
      if (u.bindings[i].format == VK_FORMAT_UNDEFINED) {
        writes[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
        writes[i].pBufferInfo = &storage;
        continue;
      }
      VkBufferViewCreateInfo vi{VK_STRUCTURE_TYPE_BUFFER_VIEW_CREATE_INFO};
      vi.buffer = buffer;
      vi.format = u.bindings[i].format;
      vi.range = stand_in_range(u.bindings[i], input);
      VkBufferView v;
      check_vk(vkCreateBufferView(d, &vi, nullptr, &v), "vkCreateBufferView");
      views.push_back(v);
      writes[i].descriptorType =
          input ? VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER : VK_DESCRIPTOR_TYPE_STORAGE_TEXEL_BUFFER;
      writes[i].pTexelBufferView = &views.back();
    }
    vkUpdateDescriptorSets(d, static_cast<uint32_t>(writes.size()), writes.data(), 0, nullptr);

    check_vk(vkResetCommandBuffer(cb, 0), "vkResetCommandBuffer");
    VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
    bi.flags = VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT;
    check_vk(vkBeginCommandBuffer(cb, &bi), "vkBeginCommandBuffer");
    vkCmdBindPipeline(cb, VK_PIPELINE_BIND_POINT_COMPUTE, handle);
    vkCmdBindDescriptorSets(cb, VK_PIPELINE_BIND_POINT_COMPUTE, p.layout, 0, 1, &set, 0, nullptr);
    const std::array<uint8_t, PipelineCache::kPushConstantBytes> zeros{};
    vkCmdPushConstants(cb, p.layout, VK_SHADER_STAGE_COMPUTE_BIT, 0, zeros.size(), zeros.data());
    vkCmdDispatch(cb, 0, 0, 0);
    check_vk(vkEndCommandBuffer(cb), "vkEndCommandBuffer");
    ctx.submit_and_wait(cb);
  }
};

}  // namespace

int serve_compiles(int argc, char** argv) {
  if (argc < 3) {
    std::fprintf(stderr, "usage: %s DEVICE VALIDATE [PARENT_PID]: compiles kernels for a diffcalib library\n",
                 kProgram);
    return 2;
  }
  if (argc >= 4) {
    prctl(PR_SET_PDEATHSIG, SIGKILL);  // ends with the thread that started it
    if (getppid() != std::atoi(argv[3])) return 0;  // which is gone already
  }
  std::unique_ptr<SecondDevice> device;
  try {
    ContextOptions o;
    o.device = argv[1];
    o.validation = std::string(argv[2]) == "1";
    o.cache_dir.assign(1, '-');  // its pipelines are never wanted again ("-": GCC 12 warns on = "-")
    device = std::make_unique<SecondDevice>(o);
  } catch (const std::exception& e) {
    std::cout << "failed " << one_line(e.what()) << std::endl;
    return 1;
  }
  std::cout << "ready " << std::hex << shaders_hash() << std::dec << std::endl;
  std::string line;
  while (std::getline(std::cin, line)) {
    try {
      device->compile(decode(line));
      const std::vector<std::string> messages = device->ctx.take_validation_messages();
      std::cout << "ok " << messages.size() << '\n';
      for (const std::string& m : messages) std::cout << one_line(m) << '\n';
      std::cout.flush();
    } catch (const std::exception& e) {
      std::cout << "error " << one_line(e.what()) << std::endl;
    }
  }
  return 0;
}

}  // namespace diffcalib::prewarm
