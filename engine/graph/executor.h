// Runs a finished graph: plans memory, uploads parameters once, records one
// command buffer (with the input uploads and output downloads it needs) and
// replays it. Changing an input (the timestep, the latents) needs no re-recording.
// The nodes that depend only on parameters and held inputs (Graph::hold_input) go
// to a second command buffer, the prologue, which runs before a run only when a
// held input has changed since the last one.
#pragma once
#include <map>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "engine/graph/graph.h"
#include "engine/graph/planner.h"
#include "engine/runtime.h"
#include "engine/vk/memory.h"
#include "engine/vk/program.h"

namespace diffcalib {

struct ExecutorOptions {
  bool timing = false;  // GPU timestamps around every dispatch (see Executor::timings)
};

class Executor {
 public:
  Executor(Runtime& rt, const Graph& g, const ExecutorOptions& options = {});
  ~Executor();
  Executor(const Executor&) = delete;
  Executor& operator=(const Executor&) = delete;

  // Converts to the input's dtype; the count must equal the input's element count.
  // A held input set to the bits it already holds leaves the prologue's results as they are.
  void set_input(const std::string& name, std::span<const float> data);
  void run();
  HostTensor read(const std::string& name) const;

  const MemoryPlan& plan() const { return plan_; }
  const vk::Program& program() const { return *program_; }
  // The kernels the prologue and then the program dispatch (vk::Program::kernel_uses).
  std::vector<vk::KernelUse> kernel_uses() const;
  // Where the Runtime has a kernel warmer: per kernel use, the event set when its first
  // dispatch is reached (vk::Program::track_progress); empty otherwise.
  std::vector<VkEvent> kernel_progress() const;
  uint64_t parameter_bytes() const { return parameter_bytes_; }
  // Bytes this executor holds on the device: parameters, inputs, outputs and arenas.
  uint64_t device_bytes() const;
  // Per node: (op label, milliseconds) of the last run, when timing was enabled.
  std::vector<std::pair<std::string, double>> timings() const { return program_->timings(); }
  double flops() const { return flops_; }  // every node's, the prologue's included
  size_t hoisted_nodes() const { return hoisted_count_; }
  size_t prologue_runs() const { return prologue_runs_; }

 private:
  struct HostLink {  // where the host reads or writes a value
    vk::Buffer staging;  // empty when the device memory is mapped
  };
  TensorRef ref(int value) const;
  void upload_parameters();
  void record();

  Runtime& rt_;
  const Graph& g_;
  ExecutorOptions options_;
  MemoryPlan plan_;
  std::vector<vk::Buffer> own_;     // per value: its own allocation (inputs, params, outputs)
  std::vector<vk::Buffer> arenas_;
  std::map<int, HostLink> links_;   // inputs and outputs
  std::unique_ptr<vk::Program> program_;
  std::unique_ptr<vk::Program> prologue_;  // the hoisted nodes; null when there are none
  bool prologue_stale_ = true;             // a held input changed since it last ran
  bool ran_ = false;                       // run() has been called (KernelWarmer::ran)
  size_t hoisted_count_ = 0, prologue_runs_ = 0;
  uint64_t parameter_bytes_ = 0;
  double flops_ = 0;
};

}  // namespace diffcalib
