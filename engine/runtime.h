// What a process needs to run graphs on one device: the Vulkan context, the
// device-memory sub-allocator and the pipeline cache. Create one and share it;
// see the thread-safety notes in README.md ("Embedding").
#pragma once
#include <memory>

#include "engine/vk/context.h"
#include "engine/vk/memory.h"
#include "engine/vk/pipeline.h"

namespace diffcalib {

struct RuntimeOptions {
  vk::ContextOptions context;
  uint64_t max_device_memory = 0;  // 0: the device heap
  bool staging_transfers = false;  // always copy through staging buffers (see Allocator)
};

class Runtime {
 public:
  explicit Runtime(const RuntimeOptions& o = {})
      : ctx_(o.context), alloc_(ctx_, o.max_device_memory, o.staging_transfers), pipelines_(ctx_) {}
  vk::Context& context() { return ctx_; }
  vk::Allocator& allocator() { return alloc_; }
  vk::PipelineCache& pipelines() { return pipelines_; }

 private:
  vk::Context ctx_;
  vk::Allocator alloc_;
  vk::PipelineCache pipelines_;
};

}  // namespace diffcalib
