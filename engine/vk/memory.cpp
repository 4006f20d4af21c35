#include "engine/vk/memory.h"

#include <unistd.h>

#include <algorithm>
#include <bit>

#include "engine/error.h"
#include "engine/vk/context.h"

namespace diffcalib::vk {

namespace {

VkDeviceSize align_up(VkDeviceSize v, VkDeviceSize a) { return (v + a - 1) / a * a; }

int find_type(const VkPhysicalDeviceMemoryProperties& p, uint32_t allowed, VkMemoryPropertyFlags want) {
  for (uint32_t i = 0; i < p.memoryTypeCount; ++i)
    if ((allowed & (1u << i)) && (p.memoryTypes[i].propertyFlags & want) == want) return static_cast<int>(i);
  return -1;
}

std::string mib(uint64_t bytes) { return std::to_string((bytes + (1 << 20) - 1) >> 20) + " MiB"; }

}  // namespace

Allocator::Allocator(Context& ctx, uint64_t budget, bool never_map) : ctx_(ctx) {
  // Probe which memory types a buffer with our usage may live in.
  VkBufferCreateInfo bi{VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO};
  bi.size = 1 << 20;
  bi.usage = VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_UNIFORM_TEXEL_BUFFER_BIT |
             VK_BUFFER_USAGE_STORAGE_TEXEL_BUFFER_BIT | VK_BUFFER_USAGE_TRANSFER_SRC_BIT |
             VK_BUFFER_USAGE_TRANSFER_DST_BIT;
  VkBuffer probe;
  check_vk(vkCreateBuffer(ctx.device(), &bi, nullptr, &probe), "vkCreateBuffer");
  VkMemoryRequirements req;
  vkGetBufferMemoryRequirements(ctx.device(), probe, &req);
  vkDestroyBuffer(ctx.device(), probe, nullptr);

  const auto& props = ctx.memory_properties();
  const VkMemoryPropertyFlags mappable = VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT;
  int unified = find_type(props, req.memoryTypeBits, VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT | mappable);
  int local = find_type(props, req.memoryTypeBits, VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT);
  // A discrete GPU's small host-visible window (BAR) is not where tensors belong.
  bool prefer_unified = unified >= 0 && ctx.info().type != VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU;
  int device_type = prefer_unified ? unified : (local >= 0 ? local : unified);
  check(device_type >= 0, "device '", ctx.info().name, "' offers no device-local memory for buffers");
  device_type_ = static_cast<uint32_t>(device_type);
  device_mappable_ = !never_map && (props.memoryTypes[device_type_].propertyFlags & mappable) == mappable;
  int host_type = find_type(props, req.memoryTypeBits, mappable | VK_MEMORY_PROPERTY_HOST_CACHED_BIT);
  if (host_type < 0) host_type = find_type(props, req.memoryTypeBits, mappable);
  check(host_type >= 0, "device '", ctx.info().name, "' offers no host-visible memory");
  host_type_ = static_cast<uint32_t>(host_type);

  uint64_t heap = props.memoryHeaps[props.memoryTypes[device_type_].heapIndex].size;
  // CPU devices report a nominal heap (lavapipe: 2 GiB) but allocate from system
  // memory: let them use up to 3/4 of it by default.
  if (ctx.info().type == VK_PHYSICAL_DEVICE_TYPE_CPU) {
    const long pages = ::sysconf(_SC_PHYS_PAGES), page = ::sysconf(_SC_PAGESIZE);
    if (pages > 0 && page > 0) heap = std::max<uint64_t>(heap, static_cast<uint64_t>(pages) * page / 4 * 3);
  }
  budget_ = budget ? budget : heap;
  block_size_ = std::min<VkDeviceSize>(256ull << 20, ctx.limits().max_allocation_size - kViewSlack);
}

Allocator::~Allocator() {
  for (auto& b : blocks_) {
    if (b.buffer) vkDestroyBuffer(ctx_.device(), b.buffer, nullptr);
    if (b.memory) vkFreeMemory(ctx_.device(), b.memory, nullptr);
  }
}

int Allocator::add_block(bool host, VkDeviceSize size, const std::string& what) {
  const uint64_t max_alloc = ctx_.limits().max_allocation_size - kViewSlack;
  if (size > max_alloc)
    fail("cannot allocate ", mib(size), " for ", what, ": larger than the device's largest allocation (",
         mib(max_alloc), ")");
  if (!host && stats_.reserved + size > budget_)
    fail("out of device memory: ", what, " needs ", mib(size), " more, ", mib(stats_.reserved),
         " of the ", mib(budget_), " budget are already reserved");
  Block b;
  b.size = size;
  b.host = host;
  VkBufferCreateInfo bi{VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO};
  bi.size = size + kViewSlack;
  // lavapipe also keys a kernel's compiled code by whether each texel view's buffer
  // has a power-of-two size: no block's does, so one compile serves every block (and
  // Prewarmer's stand-in buffer, which is not a power of two either, matches it).
  if (std::has_single_bit(bi.size)) bi.size += kAlignment;
  bi.usage = VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | VK_BUFFER_USAGE_UNIFORM_TEXEL_BUFFER_BIT |
             VK_BUFFER_USAGE_STORAGE_TEXEL_BUFFER_BIT | VK_BUFFER_USAGE_TRANSFER_SRC_BIT |
             VK_BUFFER_USAGE_TRANSFER_DST_BIT;
  check_vk(vkCreateBuffer(ctx_.device(), &bi, nullptr, &b.buffer), "vkCreateBuffer");
  VkMemoryRequirements req;
  vkGetBufferMemoryRequirements(ctx_.device(), b.buffer, &req);
  VkMemoryAllocateInfo ai{VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO};
  ai.allocationSize = req.size;
  ai.memoryTypeIndex = host ? host_type_ : device_type_;
  VkResult r = vkAllocateMemory(ctx_.device(), &ai, nullptr, &b.memory);
  if (r != VK_SUCCESS) {
    vkDestroyBuffer(ctx_.device(), b.buffer, nullptr);
    if (r == VK_ERROR_OUT_OF_DEVICE_MEMORY || r == VK_ERROR_OUT_OF_HOST_MEMORY)
      fail("out of ", host ? "host" : "device", " memory allocating ", mib(size), " for ", what, " (",
           mib(stats_.reserved), " already reserved)");
    check_vk(r, "vkAllocateMemory");
  }
  check_vk(vkBindBufferMemory(ctx_.device(), b.buffer, b.memory, 0), "vkBindBufferMemory");
  bool mappable = host || device_mappable_;
  if (mappable) {
    void* p = nullptr;
    check_vk(vkMapMemory(ctx_.device(), b.memory, 0, VK_WHOLE_SIZE, 0, &p), "vkMapMemory");
    b.mapped = static_cast<uint8_t*>(p);
  }
  b.free_ranges[0] = size;
  if (!host) stats_.reserved += size;
  blocks_.push_back(std::move(b));
  return static_cast<int>(blocks_.size() - 1);
}

Allocation Allocator::allocate_in(bool host, VkDeviceSize size, const std::string& what) {
  std::lock_guard lock(mutex_);
  size = align_up(std::max<VkDeviceSize>(size, 1), kAlignment);
  auto try_block = [&](int bi) -> Allocation {
    Block& b = blocks_[bi];
    if (b.host != host) return {};
    for (auto it = b.free_ranges.begin(); it != b.free_ranges.end(); ++it) {
      if (it->second < size) continue;
      VkDeviceSize off = it->first, left = it->second - size;
      b.free_ranges.erase(it);
      if (left) b.free_ranges[off + size] = left;
      return Allocation{b.buffer, off, size, b.mapped ? b.mapped + off : nullptr, bi, host};
    }
    return {};
  };
  for (int i = 0; i < static_cast<int>(blocks_.size()); ++i)
    if (Allocation a = try_block(i)) {
      if (!host) stats_.in_use += size, stats_.peak = std::max(stats_.peak, stats_.in_use);
      return a;
    }
  VkDeviceSize block = size > block_size_ ? size : block_size_;
  if (!host && stats_.reserved + block > budget_ && size <= block_size_) block = size;  // squeeze under the budget
  Allocation a = try_block(add_block(host, block, what));
  if (!host) stats_.in_use += size, stats_.peak = std::max(stats_.peak, stats_.in_use);
  return a;
}

Allocation Allocator::allocate(VkDeviceSize size, const std::string& what) { return allocate_in(false, size, what); }

Allocation Allocator::allocate_staging(VkDeviceSize size, const std::string& what) {
  return allocate_in(true, size, what);
}

void Allocator::free(const Allocation& a) {
  if (!a) return;
  std::lock_guard lock(mutex_);
  Block& b = blocks_.at(a.block);
  auto [it, inserted] = b.free_ranges.emplace(a.offset, a.size);
  if (!inserted) return;  // double free: ignore rather than corrupt the free list
  if (!a.host) stats_.in_use -= a.size;
  auto next = std::next(it);
  if (next != b.free_ranges.end() && it->first + it->second == next->first) {
    it->second += next->second;
    b.free_ranges.erase(next);
  }
  if (it != b.free_ranges.begin()) {
    auto prev = std::prev(it);
    if (prev->first + prev->second == it->first) {
      prev->second += it->second;
      b.free_ranges.erase(it);
    }
  }
}

MemoryStats Allocator::stats() const {
  std::lock_guard lock(mutex_);
  return stats_;
}

}  // namespace diffcalib::vk
