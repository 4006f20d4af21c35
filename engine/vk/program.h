// A recorded command buffer and everything it references (buffer views,
// descriptor sets, timestamp queries). Recorded once, replayed many times.
// Barriers are inserted only where a dispatch touches a range that an earlier
// dispatch wrote (read-after-write, write-after-write) or read (write-after-read)
// since the last barrier. Commands are kept until end(), which writes them to the
// command buffer, so the pipelines they use compile meanwhile (PipelineCache).
#pragma once
#include <vulkan/vulkan.h>

#include <array>
#include <cstdint>
#include <map>
#include <span>
#include <string>
#include <tuple>
#include <variant>
#include <vector>

#include "engine/vk/pipeline.h"

namespace diffcalib::vk {

class Context;

// A window of a tensor as one shader binding. `offset` (bytes) must be a multiple
// of the device's texel-buffer offset alignment; `elements` at most its per-binding limit.
struct TensorBinding {
  VkBuffer buffer = VK_NULL_HANDLE;
  VkDeviceSize offset = 0;
  uint64_t elements = 0;
  bool f16 = false;
  bool vec4 = false;  // read as 4-component texels (RGBA views); elements then a multiple of 4
  // fp16 read 8 halves to a texel (RGBA32UI views, unpacked in the shader); elements
  // then a multiple of 8
  bool packed8 = false;
  bool storage = false;  // an output bound as a storage buffer (the shader's "s" variant), not a texel view
  VkDeviceSize bytes() const { return elements * (f16 ? 2 : 4); }
};

// The format of the texel view a binding is read or written through.
VkFormat texel_format(const TensorBinding& b);

// What lavapipe, which compiles a kernel at its first dispatch, keys the compiled code
// by besides the pipeline: each binding's view format and whether some bits of the
// view's byte range are zero: bits 8-15 for an input (a sampler view's "last level",
// Program::view), bits 0-7 for an output (an image view's "level"). Prewarmer compiles
// these on a device of its own, in another process, while the run goes on.
struct KernelBinding {
  VkFormat format = VK_FORMAT_UNDEFINED;  // VK_FORMAT_UNDEFINED: an output bound as a storage buffer
  bool range_bits_zero = false;
  auto operator<=>(const KernelBinding&) const = default;
};
struct KernelUse {
  std::string shader;
  Output output = Output::texel_f32;
  std::vector<uint32_t> spec;
  std::vector<KernelBinding> bindings;  // the inputs, then the output
  auto operator<=>(const KernelUse&) const = default;
};

// Ticks from start to end of a timestamp pair whose counter has valid_bits bits:
// the difference modulo 2^valid_bits, so a counter that wrapped in between still
// gives the elapsed ticks (Vulkan leaves the bits above valid_bits zero).
inline uint64_t timestamp_ticks(uint64_t start, uint64_t end, uint32_t valid_bits) {
  const uint64_t mask = valid_bits >= 64 ? ~0ull : (1ull << valid_bits) - 1;
  return (end - start) & mask;
}

class Program {
 public:
  explicit Program(Context& ctx);
  ~Program();
  Program(const Program&) = delete;
  Program& operator=(const Program&) = delete;

  // Records GPU timestamps around every dispatch when `timing` is true.
  void begin(bool timing = false);
  // After begin, before the first dispatch: each kernel's first dispatch is preceded
  // by an event that the device sets when it gets there (the dispatches before it
  // done), so that the host can tell how far a run has come (kernel_progress).
  void track_progress();
  void dispatch(const Pipeline& p, std::span<const TensorBinding> inputs, const TensorBinding& output,
                const void* push, uint32_t push_bytes, std::array<uint32_t, 3> groups, const std::string& label);
  void copy(VkBuffer src, VkDeviceSize src_offset, VkBuffer dst, VkDeviceSize dst_offset, VkDeviceSize bytes);
  void end();
  // Submits and waits; the command buffer can be submitted again.
  void run();

  size_t dispatches() const { return dispatches_; }
  // Each kernel and binding formats the program dispatches, once, in order of first use.
  const std::vector<KernelUse>& kernel_uses() const { return uses_; }
  // With track_progress: per kernel use, the event set when its first dispatch is reached.
  const std::vector<VkEvent>& kernel_progress() const { return use_events_; }
  size_t barriers() const { return barriers_; }
  // After run() with timing: (label, milliseconds) per dispatch, in order.
  std::vector<std::pair<std::string, double>> timings() const;

 private:
  struct Range {
    VkBuffer buffer;
    VkDeviceSize begin, end;
  };
  struct Barrier {};
  struct Dispatch {
    const Pipeline* pipeline;
    VkDescriptorSet set;
    std::array<uint8_t, 128> push;  // PipelineCache::kPushConstantBytes
    uint32_t push_bytes;
    std::array<uint32_t, 3> groups;
    int64_t query;  // first of its timestamp pair, or -1
  };
  struct Copy {
    VkBuffer src, dst;
    VkBufferCopy region;
  };
  struct SetEvent {
    VkEvent event;
  };
  void hazard_barrier(std::span<const Range> reads, const Range& write);
  void write(const Barrier&);
  void write(const Dispatch& d);
  void write(const Copy& c);
  void write(const SetEvent& e);
  struct View {
    VkBufferView view;
    VkDeviceSize range;  // bytes from the binding's offset
  };
  View view(const TensorBinding& b, bool input);
  VkDescriptorSet allocate_set(VkDescriptorSetLayout layout);

  Context& ctx_;
  VkCommandPool pool_ = VK_NULL_HANDLE;
  VkCommandBuffer cb_ = VK_NULL_HANDLE;
  std::vector<VkDescriptorPool> descriptor_pools_;
  uint32_t sets_left_ = 0;
  std::map<std::tuple<VkBuffer, VkDeviceSize, uint64_t, bool, bool, bool, bool>, View> views_;  // last: input
  std::vector<Range> written_, read_;
  std::vector<std::variant<Barrier, Dispatch, Copy, SetEvent>> commands_;
  VkQueryPool queries_ = VK_NULL_HANDLE;
  uint32_t query_capacity_ = 0, queries_used_ = 0;
  std::vector<std::string> labels_;
  std::vector<KernelUse> uses_;
  bool track_progress_ = false;
  std::vector<VkEvent> use_events_;
  bool timing_ = false, recording_ = false, recorded_ = false;
  size_t dispatches_ = 0, barriers_ = 0;
};

}  // namespace diffcalib::vk
