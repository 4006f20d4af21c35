// What an executor tells a kernel warmer about its programs: a driver that compiles
// each kernel at its first dispatch (lavapipe) can then have them compiled ahead, in
// another process (engine/prewarm/). The executor calls only this.
#pragma once
#include <vulkan/vulkan.h>

#include <string>
#include <vector>

#include "engine/vk/program.h"

namespace diffcalib::vk {

class KernelWarmer {
 public:
  virtual ~KernelWarmer() = default;
  // A program was recorded: its kernels in dispatch order, and per kernel the event
  // set just before its first dispatch (Program::track_progress), where given.
  virtual void warm(const std::vector<KernelUse>& uses, const std::vector<VkEvent>& progress = {}) = 0;
  // The program that owns these events is going: forget what looks at them.
  virtual void forget(const std::vector<VkEvent>& progress) = 0;
  // The program ran: its kernels are compiled.
  virtual void ran(const std::vector<KernelUse>& uses) = 0;
  // Validation messages from the warmer's own device, if it has one; clears them.
  virtual std::vector<std::string> take_validation_messages() { return {}; }
};

}  // namespace diffcalib::vk
