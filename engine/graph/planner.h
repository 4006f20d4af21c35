// Assigns device memory to a graph's intermediate values by liveness: values
// whose lifetimes do not overlap share bytes. Inputs, parameters and marked
// outputs get memory of their own (they outlive a run).
#pragma once
#include <cstdint>
#include <vector>

#include "engine/graph/graph.h"

namespace diffcalib {

struct MemoryPlan {
  static constexpr int kOwn = -1;   // value has its own allocation (input, param, output)
  std::vector<int> arena;           // per value: arena index, kOwn, or the owner's arena for aliases
  std::vector<uint64_t> offset;     // per value: byte offset within its arena
  std::vector<uint64_t> arena_bytes;
  uint64_t activation_bytes = 0;    // sum of every intermediate's size (what no reuse would need)
  uint64_t planned_bytes() const {
    uint64_t s = 0;
    for (uint64_t b : arena_bytes) s += b;
    return s;
  }
};

// arena_capacity: the most bytes one arena may hold (the device's largest allocation).
MemoryPlan plan_memory(const Graph& g, uint64_t arena_capacity, uint64_t alignment = 256);

// The device bytes an Executor of `g` will hold: parameters that some node reads,
// the planned activation arenas, and inputs and outputs. Works on graphs built
// with shape-only parameters, so memory can be planned before weights load.
struct GraphMemory {
  uint64_t parameter_bytes = 0, activation_bytes = 0, io_bytes = 0;
  // elements of the largest input or intermediate value: what one binding must span
  // where an op cannot split it (a sample of a convolution, for one)
  uint64_t largest_activation = 0;
  uint64_t total() const { return parameter_bytes + activation_bytes + io_bytes; }
};
GraphMemory graph_memory(const Graph& g);

}  // namespace diffcalib
