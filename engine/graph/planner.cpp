#include "engine/graph/planner.h"

#include <algorithm>
#include <numeric>

#include "engine/error.h"

namespace diffcalib {

MemoryPlan plan_memory(const Graph& g, uint64_t arena_capacity, uint64_t alignment) {
  const auto& values = g.values();
  const auto& nodes = g.nodes();
  const size_t n = values.size();
  MemoryPlan plan;
  plan.arena.assign(n, MemoryPlan::kOwn);
  plan.offset.assign(n, 0);

  // Lifetime of each storage value: from its producing node to its last reader
  // (readers of its aliases count).
  std::vector<int> first(n, -1), last(n, -1);
  for (size_t i = 0; i < n; ++i)
    if (values[i].kind == ValueKind::intermediate && !values[i].output) first[i] = last[i] = values[i].producer;
  const std::vector<bool> hoisted = g.hoisted_nodes();
  const int end = static_cast<int>(nodes.size());
  for (size_t k = 0; k < nodes.size(); ++k)
    for (int in : nodes[k].inputs) {
      int s = g.storage_of(in);
      if (first[s] < 0) continue;
      // a hoisted node's result that the other nodes read outlives every run of
      // theirs (it is made once, before them): alive from the start to the end
      if (hoisted[static_cast<size_t>(values[s].producer)] && !hoisted[k]) first[s] = 0, last[s] = end;
      last[s] = std::max(last[s], static_cast<int>(k));
    }

  std::vector<size_t> order;
  std::vector<uint64_t> bytes(n, 0);
  for (size_t i = 0; i < n; ++i) {
    if (first[i] < 0) continue;
    bytes[i] = (numel(values[i].shape) * dtype_size(values[i].dtype) + alignment - 1) / alignment * alignment;
    check(bytes[i] <= arena_capacity, "tensor '", values[i].name, "' ", values[i].shape, " needs ", bytes[i],
          " bytes, more than the device's largest allocation (", arena_capacity, ")");
    plan.activation_bytes += bytes[i];
    order.push_back(i);
  }
  // Greedy by size: the largest values first, each at the lowest offset of the first
  // arena where it overlaps no value alive at the same time.
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) { return bytes[a] > bytes[b]; });
  struct Placed {
    uint64_t begin, end;
    int first, last;
  };
  std::vector<std::vector<Placed>> arenas;
  for (size_t v : order) {
    bool done = false;
    for (size_t a = 0; a < arenas.size() && !done; ++a) {
      std::vector<Placed> clash;
      for (const Placed& p : arenas[a])
        if (p.first <= last[v] && first[v] <= p.last) clash.push_back(p);
      std::sort(clash.begin(), clash.end(), [](const Placed& x, const Placed& y) { return x.begin < y.begin; });
      uint64_t at = 0;
      for (const Placed& p : clash) {
        if (at + bytes[v] <= p.begin) break;
        at = std::max(at, p.end);
      }
      if (at + bytes[v] <= arena_capacity) {
        arenas[a].push_back({at, at + bytes[v], first[v], last[v]});
        plan.arena[v] = static_cast<int>(a);
        plan.offset[v] = at;
        done = true;
      }
    }
    if (!done) {
      arenas.push_back({{0, bytes[v], first[v], last[v]}});
      plan.arena[v] = static_cast<int>(arenas.size() - 1);
      plan.offset[v] = 0;
    }
  }
  for (const auto& a : arenas) {
    uint64_t top = 0;
    for (const Placed& p : a) top = std::max(top, p.end);
    plan.arena_bytes.push_back(top);
  }
  for (size_t i = 0; i < n; ++i)
    if (values[i].kind == ValueKind::alias) {
      int s = g.storage_of(static_cast<int>(i));
      plan.arena[i] = plan.arena[s];
      plan.offset[i] = plan.offset[s];
    }
  return plan;
}

GraphMemory graph_memory(const Graph& g) {
  GraphMemory m;
  m.activation_bytes = plan_memory(g, uint64_t(1) << 62).planned_bytes();
  std::vector<bool> read(g.values().size(), false);
  for (const Node& n : g.nodes())
    for (int in : n.inputs) read[static_cast<size_t>(g.storage_of(in))] = true;
  for (size_t i = 0; i < g.values().size(); ++i) {
    const ValueInfo& v = g.values()[i];
    const uint64_t bytes = static_cast<uint64_t>(numel(v.shape)) * dtype_size(v.dtype);
    if (v.kind == ValueKind::param && read[i]) m.parameter_bytes += bytes;
    if (v.kind == ValueKind::input || v.output) m.io_bytes += bytes;
    if (v.kind == ValueKind::input || v.kind == ValueKind::intermediate)
      m.largest_activation = std::max(m.largest_activation, static_cast<uint64_t>(numel(v.shape)));
  }
  return m;
}

}  // namespace diffcalib
