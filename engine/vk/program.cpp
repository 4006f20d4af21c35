#include "engine/vk/program.h"

#include <algorithm>
#include <cstring>

#include "engine/error.h"
#include "engine/vk/context.h"
#include "engine/vk/memory.h"
#include "engine/vk/pipeline.h"

namespace diffcalib::vk {

namespace {
constexpr uint32_t kSetsPerPool = 512;
constexpr uint32_t kMaxBindingsPerSet = 8;

bool overlaps(VkBuffer b, VkDeviceSize lo, VkDeviceSize hi, VkBuffer b2, VkDeviceSize lo2, VkDeviceSize hi2) {
  return b == b2 && lo < hi2 && lo2 < hi;
}
}  // namespace

VkFormat texel_format(const TensorBinding& b) {
  return b.packed8 ? VK_FORMAT_R32G32B32A32_UINT
         : b.vec4  ? (b.f16 ? VK_FORMAT_R16G16B16A16_SFLOAT : VK_FORMAT_R32G32B32A32_SFLOAT)
                   : (b.f16 ? VK_FORMAT_R16_SFLOAT : VK_FORMAT_R32_SFLOAT);
}

Program::Program(Context& ctx) : ctx_(ctx) {
  VkCommandPoolCreateInfo pi{VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO};
  pi.queueFamilyIndex = ctx_.queue_family();
  check_vk(vkCreateCommandPool(ctx_.device(), &pi, nullptr, &pool_), "vkCreateCommandPool");
  VkCommandBufferAllocateInfo ai{VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO};
  ai.commandPool = pool_;
  ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
  ai.commandBufferCount = 1;
  check_vk(vkAllocateCommandBuffers(ctx_.device(), &ai, &cb_), "vkAllocateCommandBuffers");
}

Program::~Program() {
  VkDevice d = ctx_.device();
  for (VkEvent e : use_events_) vkDestroyEvent(d, e, nullptr);
  for (auto& [key, v] : views_) vkDestroyBufferView(d, v.view, nullptr);
  for (auto p : descriptor_pools_) vkDestroyDescriptorPool(d, p, nullptr);
  if (queries_) vkDestroyQueryPool(d, queries_, nullptr);
  if (pool_) vkDestroyCommandPool(d, pool_, nullptr);
}

void Program::begin(bool timing) {
  check(!recorded_ && !recording_, "Program::begin: a program is recorded once");
  timing_ = timing && ctx_.limits().timestamps;
  recording_ = true;
}

VkDescriptorSet Program::allocate_set(VkDescriptorSetLayout layout) {
  if (sets_left_ == 0) {
    VkDescriptorPoolSize sizes[] = {
        {VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER, kSetsPerPool * kMaxBindingsPerSet},
        {VK_DESCRIPTOR_TYPE_STORAGE_TEXEL_BUFFER, kSetsPerPool},
        {VK_DESCRIPTOR_TYPE_STORAGE_BUFFER, kSetsPerPool},
    };
    VkDescriptorPoolCreateInfo ci{VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO};
    ci.maxSets = kSetsPerPool;
    ci.poolSizeCount = 3;
    ci.pPoolSizes = sizes;
    VkDescriptorPool pool;
    check_vk(vkCreateDescriptorPool(ctx_.device(), &ci, nullptr, &pool), "vkCreateDescriptorPool");
    descriptor_pools_.push_back(pool);
    sets_left_ = kSetsPerPool;
  }
  VkDescriptorSetAllocateInfo ai{VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO};
  ai.descriptorPool = descriptor_pools_.back();
  ai.descriptorSetCount = 1;
  ai.pSetLayouts = &layout;
  VkDescriptorSet set;
  check_vk(vkAllocateDescriptorSets(ctx_.device(), &ai, &set), "vkAllocateDescriptorSets");
  --sets_left_;
  return set;
}

Program::View Program::view(const TensorBinding& b, bool input) {
  const auto& lim = ctx_.limits();
  check(b.elements > 0, "binding of zero elements");
  check(b.offset % lim.min_texel_offset_alignment == 0, "binding offset ", b.offset,
        " is not a multiple of the texel-buffer alignment ", lim.min_texel_offset_alignment);
  check(!b.vec4 || b.elements % 4 == 0, "vec4 binding of ", b.elements, " elements");
  check(!b.packed8 || (b.f16 && !b.vec4 && b.elements % 8 == 0), "packed fp16 binding of ", b.elements, " elements");
  const uint64_t texels = b.packed8 ? b.elements / 8 : b.vec4 ? b.elements / 4 : b.elements;
  check(texels <= lim.max_texel_buffer_elements, "binding of ", b.elements,
        " elements exceeds the device's per-binding limit of ", lim.max_texel_buffer_elements, " texels");
  auto key = std::make_tuple(b.buffer, b.offset, b.elements, b.f16, b.vec4, b.packed8, input);
  if (auto it = views_.find(key); it != views_.end()) return it->second;
  VkBufferViewCreateInfo ci{VK_STRUCTURE_TYPE_BUFFER_VIEW_CREATE_INFO};
  ci.buffer = b.buffer;
  ci.format = texel_format(b);
  ci.offset = b.offset;
  ci.range = b.bytes();
  // lavapipe compiles a kernel anew for each combination of its views' sizes having
  // bits 8-15 zero or not (llvmpipe takes a sampler view's byte size, through a union,
  // for its last mip level, and keys the compiled code by "level zero only"), so the
  // same pipeline used on tensors of different sizes compiled twice or more, seconds
  // each. An input view whose size has those bits zero is made 256 bytes longer; the
  // block holds that much past its last allocation (Allocator::kViewSlack), and no
  // kernel relies on a read past its tensor's elements returning zero. The hazard
  // tracking counts the longer range as read (barriers cost nothing there). Outputs
  // keep their exact range: stores past it must stay dropped. CPU devices only.
  const uint64_t texel_bytes = b.bytes() / texels;
  if (input && ctx_.is_cpu() && ((ci.range >> 8) & 0xff) == 0 &&
      texels + Allocator::kViewSlack / texel_bytes <= lim.max_texel_buffer_elements)
    ci.range += Allocator::kViewSlack;
  VkBufferView v;
  check_vk(vkCreateBufferView(ctx_.device(), &ci, nullptr, &v), "vkCreateBufferView");
  views_[key] = {v, ci.range};
  return {v, ci.range};
}

void Program::hazard_barrier(std::span<const Range> reads, const Range& write) {
  bool hazard = false;
  for (const Range& w : written_) {
    for (const Range& r : reads) hazard |= overlaps(r.buffer, r.begin, r.end, w.buffer, w.begin, w.end);
    hazard |= overlaps(write.buffer, write.begin, write.end, w.buffer, w.begin, w.end);
  }
  for (const Range& r : read_) hazard |= overlaps(write.buffer, write.begin, write.end, r.buffer, r.begin, r.end);
  if (hazard) {
    commands_.emplace_back(Barrier{});
    ++barriers_;
    written_.clear();
    read_.clear();
  }
  read_.insert(read_.end(), reads.begin(), reads.end());
  written_.push_back(write);
}

void Program::dispatch(const Pipeline& p, std::span<const TensorBinding> inputs, const TensorBinding& output,
                       const void* push, uint32_t push_bytes, std::array<uint32_t, 3> groups,
                       const std::string& label) {
  check(recording_, "Program::dispatch outside begin/end");
  check(static_cast<int>(inputs.size()) == p.inputs, p.name, ": pipeline expects ", p.inputs, " inputs, got ",
        inputs.size());
  check(push_bytes <= PipelineCache::kPushConstantBytes, p.name, ": push constants too large");
  for (int i = 0; i < 3; ++i)
    check(groups[i] >= 1 && groups[i] <= ctx_.limits().max_workgroup_count[i], p.name, ": workgroup count ",
          groups[i], " on axis ", i, " is outside the device limit ", ctx_.limits().max_workgroup_count[i]);

  std::vector<Range> reads;
  std::vector<VkBufferView> views;
  KernelUse use{p.name, p.output, p.spec, {}};
  for (const auto& in : inputs) {
    const View v = view(in, true);
    views.push_back(v.view);
    reads.push_back({in.buffer, in.offset, in.offset + v.range});
    use.bindings.push_back({texel_format(in), ((v.range >> 8) & 0xff) == 0});
  }
  check(!output.storage || (output.offset % ctx_.limits().min_storage_offset_alignment == 0 &&
                            output.bytes() <= ctx_.limits().max_storage_buffer_range),
        p.name, ": storage-buffer output outside the device's offset alignment or range");
  if (output.storage) {
    use.bindings.push_back({VK_FORMAT_UNDEFINED, false});
  } else {
    const View v = view(output, false);
    views.push_back(v.view);
    use.bindings.push_back({texel_format(output), (v.range & 0xff) == 0});
  }
  const bool first_use = std::find(uses_.begin(), uses_.end(), use) == uses_.end();
  if (first_use) uses_.push_back(std::move(use));
  const VkDescriptorBufferInfo out_buffer{output.buffer, output.offset, output.bytes()};
  hazard_barrier(reads, {output.buffer, output.offset, output.offset + output.bytes()});

  VkDescriptorSet set = allocate_set(p.set_layout);
  std::vector<VkWriteDescriptorSet> writes(inputs.size() + 1);
  for (size_t i = 0; i < writes.size(); ++i) {
    writes[i] = {VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET};
    writes[i].dstSet = set;
    writes[i].dstBinding = static_cast<uint32_t>(i);
    writes[i].descriptorCount = 1;
    if (i < inputs.size()) {
      writes[i].descriptorType = VK_DESCRIPTOR_TYPE_UNIFORM_TEXEL_BUFFER;
      writes[i].pTexelBufferView = &views[i];
    } else if (output.storage) {
      writes[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_BUFFER;
      writes[i].pBufferInfo = &out_buffer;
    } else {
      writes[i].descriptorType = VK_DESCRIPTOR_TYPE_STORAGE_TEXEL_BUFFER;
      writes[i].pTexelBufferView = &views[i];
    }
  }
  vkUpdateDescriptorSets(ctx_.device(), static_cast<uint32_t>(writes.size()), writes.data(), 0, nullptr);

  static_assert(sizeof(Dispatch::push) == PipelineCache::kPushConstantBytes);
  Dispatch cmd{&p, set, {}, push_bytes, groups, -1};
  if (push_bytes) std::memcpy(cmd.push.data(), push, push_bytes);
  if (timing_) {
    if (queries_used_ + 2 > query_capacity_) {
      // Queries live in one pool; grow by re-creating is impossible mid-recording, so
      // reserve generously at the first timed dispatch.
      check(query_capacity_ == 0, "Program: more than ", query_capacity_ / 2, " timed dispatches");
      query_capacity_ = 2 * 8192;
      VkQueryPoolCreateInfo qi{VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO};
      qi.queryType = VK_QUERY_TYPE_TIMESTAMP;
      qi.queryCount = query_capacity_;
      check_vk(vkCreateQueryPool(ctx_.device(), &qi, nullptr, &queries_), "vkCreateQueryPool");
    }
    cmd.query = queries_used_;
    queries_used_ += 2;
    labels_.push_back(label);
  }
  if (first_use && track_progress_) {
    // set where the queue gets to this kernel, just before lavapipe compiles it
    VkEventCreateInfo ei{VK_STRUCTURE_TYPE_EVENT_CREATE_INFO};
    VkEvent e;
    check_vk(vkCreateEvent(ctx_.device(), &ei, nullptr, &e), "vkCreateEvent");
    use_events_.push_back(e);
    commands_.emplace_back(SetEvent{e});
  }
  commands_.emplace_back(cmd);
  ++dispatches_;
}

void Program::track_progress() {
  check(recording_ && uses_.empty(), "Program::track_progress before the first dispatch");
  track_progress_ = true;
}

void Program::write(const SetEvent& e) { vkCmdSetEvent(cb_, e.event, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT); }

void Program::write(const Barrier&) {
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
  mb.dstAccessMask = VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_READ_BIT |
                     VK_ACCESS_TRANSFER_WRITE_BIT;
  VkPipelineStageFlags stages = VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT;
  vkCmdPipelineBarrier(cb_, stages, stages, 0, 1, &mb, 0, nullptr, 0, nullptr);
}

void Program::write(const Dispatch& d) {
  const auto q = static_cast<uint32_t>(d.query);
  if (d.query >= 0) {
    vkCmdResetQueryPool(cb_, queries_, q, 2);
    vkCmdWriteTimestamp(cb_, VK_PIPELINE_STAGE_TOP_OF_PIPE_BIT, queries_, q);
  }
  vkCmdBindPipeline(cb_, VK_PIPELINE_BIND_POINT_COMPUTE, d.pipeline->handle());
  vkCmdBindDescriptorSets(cb_, VK_PIPELINE_BIND_POINT_COMPUTE, d.pipeline->layout, 0, 1, &d.set, 0, nullptr);
  if (d.push_bytes)
    vkCmdPushConstants(cb_, d.pipeline->layout, VK_SHADER_STAGE_COMPUTE_BIT, 0, d.push_bytes, d.push.data());
  vkCmdDispatch(cb_, d.groups[0], d.groups[1], d.groups[2]);
  if (d.query >= 0) vkCmdWriteTimestamp(cb_, VK_PIPELINE_STAGE_BOTTOM_OF_PIPE_BIT, queries_, q + 1);
}

void Program::write(const Copy& c) { vkCmdCopyBuffer(cb_, c.src, c.dst, 1, &c.region); }

void Program::copy(VkBuffer src, VkDeviceSize src_offset, VkBuffer dst, VkDeviceSize dst_offset, VkDeviceSize bytes) {
  check(recording_, "Program::copy outside begin/end");
  Range r{src, src_offset, src_offset + bytes};
  hazard_barrier({&r, 1}, {dst, dst_offset, dst_offset + bytes});
  commands_.emplace_back(Copy{src, dst, {src_offset, dst_offset, bytes}});
}

void Program::end() {
  check(recording_, "Program::end without begin");
  VkCommandBufferBeginInfo bi{VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO};
  check_vk(vkBeginCommandBuffer(cb_, &bi), "vkBeginCommandBuffer");
  for (const auto& c : commands_) std::visit([this](const auto& cmd) { write(cmd); }, c);
  commands_.clear();
  commands_.shrink_to_fit();
  // Make every write visible to the host and to whatever the next submission does.
  VkMemoryBarrier mb{VK_STRUCTURE_TYPE_MEMORY_BARRIER};
  mb.srcAccessMask = VK_ACCESS_SHADER_WRITE_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
  mb.dstAccessMask = VK_ACCESS_HOST_READ_BIT | VK_ACCESS_SHADER_READ_BIT | VK_ACCESS_SHADER_WRITE_BIT |
                     VK_ACCESS_TRANSFER_READ_BIT | VK_ACCESS_TRANSFER_WRITE_BIT;
  vkCmdPipelineBarrier(cb_, VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT | VK_PIPELINE_STAGE_TRANSFER_BIT,
                       VK_PIPELINE_STAGE_HOST_BIT | VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT |
                           VK_PIPELINE_STAGE_TRANSFER_BIT,
                       0, 1, &mb, 0, nullptr, 0, nullptr);
  check_vk(vkEndCommandBuffer(cb_), "vkEndCommandBuffer");
  recording_ = false;
  recorded_ = true;
}

void Program::run() {
  check(recorded_, "Program::run before the program was recorded");
  ctx_.submit_and_wait(cb_);
}

std::vector<std::pair<std::string, double>> Program::timings() const {
  std::vector<std::pair<std::string, double>> out;
  if (!timing_ || queries_used_ == 0) return out;
  std::vector<uint64_t> ticks(queries_used_);
  check_vk(vkGetQueryPoolResults(ctx_.device(), queries_, 0, queries_used_, ticks.size() * sizeof(uint64_t),
                                 ticks.data(), sizeof(uint64_t), VK_QUERY_RESULT_64_BIT | VK_QUERY_RESULT_WAIT_BIT),
           "vkGetQueryPoolResults");
  const double ns = ctx_.limits().timestamp_period_ns;
  out.reserve(labels_.size());
  for (size_t i = 0; i < labels_.size(); ++i)
    out.emplace_back(labels_[i], static_cast<double>(timestamp_ticks(ticks[2 * i], ticks[2 * i + 1],
                                                                     ctx_.limits().timestamp_valid_bits)) *
                                     ns * 1e-6);
  return out;
}

}  // namespace diffcalib::vk
