// What a process needs to run graphs on one device: the Vulkan context, the
// device-memory sub-allocator and the pipeline cache. Create one and share it;
// see the thread-safety notes in docs/embedding.md.
#pragma once
#include <memory>

#include "engine/vk/context.h"
#include "engine/vk/memory.h"
#include "engine/vk/pipeline.h"
#include "engine/prewarm/prewarmer.h"
#include "engine/vk/kernel_warmer.h"

namespace diffcalib {

struct RuntimeOptions {
  vk::ContextOptions context;
  uint64_t max_device_memory = 0;  // 0: the device heap
  bool staging_transfers = false;  // always copy through staging buffers (see Allocator)
};

class Runtime {
 public:
  explicit Runtime(const RuntimeOptions& o = {})
      : ctx_(o.context), alloc_(ctx_, o.max_device_memory, o.staging_transfers), pipelines_(ctx_) {
    warmer_ = prewarm::make_warmer(ctx_);
  }
  vk::Context& context() { return ctx_; }
  vk::Allocator& allocator() { return alloc_; }
  vk::PipelineCache& pipelines() { return pipelines_; }
  // Compiles kernels ahead in a second process where the driver compiles at first
  // dispatch (engine/prewarm/); null elsewhere.
  vk::KernelWarmer* warmer() { return warmer_.get(); }

 private:
  vk::Context ctx_;
  vk::Allocator alloc_;
  vk::PipelineCache pipelines_;
  std::unique_ptr<vk::KernelWarmer> warmer_;  // last: stops first
};

}  // namespace diffcalib
