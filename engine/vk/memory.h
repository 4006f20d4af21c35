// Device memory: a sub-allocator over a few large VkDeviceMemory blocks (Vulkan
// Memory Allocator is not packaged in Debian), each block wrapped in one VkBuffer
// usable as storage, texel and transfer buffer. Tensors are byte ranges of blocks.
#pragma once
#include <vulkan/vulkan.h>

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

namespace diffcalib::vk {

class Context;

struct Allocation {
  VkBuffer buffer = VK_NULL_HANDLE;
  VkDeviceSize offset = 0;
  VkDeviceSize size = 0;
  uint8_t* mapped = nullptr;  // host pointer when the memory is host-visible
  int block = -1;
  bool host = false;          // a staging allocation
  explicit operator bool() const { return buffer != VK_NULL_HANDLE; }
};

struct MemoryStats {
  uint64_t in_use = 0;     // bytes handed out now
  uint64_t peak = 0;       // most bytes handed out at once
  uint64_t reserved = 0;   // bytes of VkDeviceMemory held
};

class Allocator {
 public:
  // budget: the most device bytes to reserve (0: the device heap's size).
  // never_map: treat device memory as not host-visible even where it is, so uploads and
  // downloads go through staging buffers as on discrete GPUs (tests use it on lavapipe).
  Allocator(Context& ctx, uint64_t budget = 0, bool never_map = false);
  ~Allocator();
  Allocator(const Allocator&) = delete;
  Allocator& operator=(const Allocator&) = delete;

  // Device-local memory (host-mapped too where the device has unified memory).
  Allocation allocate(VkDeviceSize size, const std::string& what);
  // Host-visible memory for uploads/downloads on devices whose memory is not mappable.
  Allocation allocate_staging(VkDeviceSize size, const std::string& what);
  void free(const Allocation& a);

  bool device_memory_mappable() const { return device_mappable_; }
  MemoryStats stats() const;
  uint64_t budget() const { return budget_; }
  static constexpr VkDeviceSize kAlignment = 256;
  // Bytes past the end of every block's last allocation that still lie inside its
  // VkBuffer, so an input view may run that far beyond its tensor (Program::view).
  static constexpr VkDeviceSize kViewSlack = 256;

 private:
  struct Block {
    VkDeviceMemory memory = VK_NULL_HANDLE;
    VkBuffer buffer = VK_NULL_HANDLE;
    VkDeviceSize size = 0;
    uint8_t* mapped = nullptr;
    bool host = false;
    std::map<VkDeviceSize, VkDeviceSize> free_ranges;  // offset -> size
  };
  Allocation allocate_in(bool host, VkDeviceSize size, const std::string& what);
  int add_block(bool host, VkDeviceSize size, const std::string& what);

  Context& ctx_;
  uint32_t device_type_ = 0, host_type_ = 0;
  bool device_mappable_ = false;
  uint64_t budget_ = 0;
  VkDeviceSize block_size_ = 0;
  std::vector<Block> blocks_;
  MemoryStats stats_;
  mutable std::mutex mutex_;
};

// A move-only owner of one allocation.
class Buffer {
 public:
  Buffer() = default;
  Buffer(Allocator& a, VkDeviceSize size, const std::string& what, bool staging = false)
      : alloc_(&a), a_(staging ? a.allocate_staging(size, what) : a.allocate(size, what)) {}
  ~Buffer() { reset(); }
  Buffer(Buffer&& o) noexcept : alloc_(o.alloc_), a_(o.a_) { o.a_ = {}; }
  Buffer& operator=(Buffer&& o) noexcept {
    if (this != &o) {
      reset();
      alloc_ = o.alloc_;
      a_ = o.a_;
      o.a_ = {};
    }
    return *this;
  }
  void reset() {
    if (a_) alloc_->free(a_);
    a_ = {};
  }
  const Allocation& get() const { return a_; }
  VkBuffer buffer() const { return a_.buffer; }
  VkDeviceSize offset() const { return a_.offset; }
  VkDeviceSize size() const { return a_.size; }
  uint8_t* mapped() const { return a_.mapped; }
  explicit operator bool() const { return static_cast<bool>(a_); }

 private:
  Allocator* alloc_ = nullptr;
  Allocation a_;
};

}  // namespace diffcalib::vk
