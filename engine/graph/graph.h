// The graph builder: tensor values and the ops that produce them. Models are
// written against this API (see engine/ops/ops.h for the op functions); the
// planner and executor turn a finished graph into one recorded command buffer.
#pragma once
#include <functional>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "engine/graph/tensor.h"
#include "engine/kernel_options.h"

namespace diffcalib {

class Graph;
class Dispatcher;
struct TensorRef;

// One node's work: validates nothing (the op functions in engine/ops do that at
// build time) and records its dispatches against resolved tensor locations.
class Op {
 public:
  virtual ~Op() = default;
  virtual std::string name() const = 0;
  virtual void record(Dispatcher& d, std::span<const TensorRef> inputs, const TensorRef& output) const = 0;
  // Floating-point operations of one execution (for benchmarks); 0 when not meaningful.
  virtual double flops(std::span<const TensorRef> inputs, const TensorRef& output) const {
    (void)inputs, (void)output;
    return 0;
  }
};

enum class ValueKind { input, param, intermediate, alias };

struct ValueInfo {
  std::string name;
  Shape shape;
  DType dtype = DType::f32;
  ValueKind kind = ValueKind::intermediate;
  int producer = -1;        // node index for intermediates
  int alias_of = -1;        // for aliases (reshape): the value whose memory this is
  bool output = false;      // kept after execution, readable by the host
  bool held = false;        // an input set once and seldom changed (Graph::hold_input)
  bool shape_only = false;  // a parameter without values (see Graph::shape_only_param)
  bool released = false;    // its values were dropped after upload (Graph::release_parameter_values)
  std::vector<float> data;  // parameters: host values, converted to dtype on upload
  // lazy parameters: makes the values when the executor uploads them (data stays empty)
  std::function<std::vector<float>()> source;
};

struct Node {
  std::unique_ptr<Op> op;
  std::vector<int> inputs;
  int output = -1;
};

// A handle to a value of a graph.
class Value {
 public:
  Value() = default;
  Value(Graph* g, int id) : g_(g), id_(id) {}
  int id() const { return id_; }
  Graph* graph() const { return g_; }
  const Shape& shape() const;
  DType dtype() const;
  int64_t dim(int i) const;  // negative counts from the end
  int rank() const { return static_cast<int>(shape().size()); }
  explicit operator bool() const { return g_ != nullptr; }

 private:
  Graph* g_ = nullptr;
  int id_ = -1;
};

class Graph {
 public:
  // The storage dtype of activations made by ops (f32, or f16 for the fast path).
  explicit Graph(DType activations = DType::f32) : activation_dtype_(activations) {}

  Value input(const std::string& name, const Shape& shape, DType dtype = DType::f32);
  Value param(const std::string& name, const Shape& shape, std::vector<float> data, DType dtype);
  Value param(const std::string& name, const HostTensor& t, DType dtype) { return param(name, t.shape, t.data, dtype); }
  // A parameter with a shape and no values: graphs built to be measured (parameter
  // counts, memory plans), never run. The executor refuses them.
  Value shape_only_param(const std::string& name, const Shape& shape, DType dtype);
  // A parameter whose values `source` makes only when an executor uploads them, so a
  // model's weights are read from its checkpoint (or transformed) one tensor at a time
  // instead of all being held on the host. `source` must return numel(shape) values.
  Value lazy_param(const std::string& name, const Shape& shape, std::function<std::vector<float>()> source,
                   DType dtype);
  // Calls f with parameter `id`'s values: its data, or what its source makes (checked
  // against the shape). Throws for shape-only and released parameters.
  void with_param_values(int id, const std::function<void(const std::vector<float>&)>& f) const;
  // Drops every parameter's host values and sources once an executor has uploaded
  // them: the graph keeps its structure (names, shapes), and a second executor on it
  // is refused. Returns the bytes of host values freed.
  uint64_t release_parameter_values();
  // Bytes of parameter values the graph holds on the host (eager data only).
  uint64_t parameter_host_bytes() const;
  // Shares the memory of `v` with another shape of the same element count (no copy).
  Value reshape(Value v, const Shape& shape);
  Value add(std::unique_ptr<Op> op, std::vector<Value> inputs, const Shape& shape, DType dtype);
  void mark_output(Value v, const std::string& name);
  // Marks an input as one the caller sets once and seldom changes (a text embedding):
  // the nodes that depend only on held inputs and parameters (hoisted_nodes) then run
  // when a held input changes, not on every run. Their results are the same bits.
  void hold_input(Value v);
  // Per node: true when every input is a parameter, a held input or a hoisted node's
  // result (nodes without inputs, workspaces, never are).
  std::vector<bool> hoisted_nodes() const;

  DType activation_dtype() const { return activation_dtype_; }
  // The kernel forms ops choose as they are added: a builder sets the device's
  // (vk::Context::kernels) before it builds. On CPU devices ops may then take forms
  // that only pay there, such as Winograd convolutions. Any graph runs on any
  // device; this only steers speed and memory.
  void set_kernels(const KernelOptions& k) { kernels_ = k; }
  const KernelOptions& kernels() const { return kernels_; }
  void set_cpu_kernels(bool on) {  // (forms for CPU devices are never for matrix units)
    kernels_.cpu = on;
    if (on) kernels_.coopmat = false;
  }
  bool cpu_kernels() const { return kernels_.cpu; }
  // Winograd convolutions where the CPU kernels take them. A memory plan turns them
  // off where their larger weights would not fit its budget.
  void set_winograd(bool on) { kernels_.winograd = on; }
  bool winograd() const { return kernels_.winograd; }
  const std::vector<ValueInfo>& values() const { return values_; }
  const std::vector<Node>& nodes() const { return nodes_; }
  const ValueInfo& value(int id) const { return values_.at(id); }
  ValueInfo& value(int id) { return values_.at(id); }
  int find(const std::string& name) const;  // -1 when absent
  // The value that owns the memory of `id` (follows aliases).
  int storage_of(int id) const;

 private:
  DType activation_dtype_;
  KernelOptions kernels_;
  std::vector<ValueInfo> values_;
  std::vector<Node> nodes_;
};

}  // namespace diffcalib
