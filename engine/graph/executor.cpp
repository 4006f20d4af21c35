#include "engine/graph/executor.h"

#include <cstring>
#include <optional>

#include "engine/error.h"
#include "engine/graph/dispatcher.h"

namespace diffcalib {

namespace {

void encode(std::span<const float> src, DType dtype, uint8_t* dst) {
  if (dtype == DType::f32) {
    std::memcpy(dst, src.data(), src.size() * sizeof(float));
    return;
  }
  auto* h = reinterpret_cast<uint16_t*>(dst);
  for (size_t i = 0; i < src.size(); ++i) h[i] = float_to_half(src[i]);
}

void decode(const uint8_t* src, DType dtype, std::span<float> dst) {
  if (dtype == DType::f32) {
    std::memcpy(dst.data(), src, dst.size() * sizeof(float));
    return;
  }
  auto* h = reinterpret_cast<const uint16_t*>(src);
  for (size_t i = 0; i < dst.size(); ++i) dst[i] = half_to_float(h[i]);
}

uint64_t value_bytes(const ValueInfo& v) { return static_cast<uint64_t>(numel(v.shape)) * dtype_size(v.dtype); }

}  // namespace

Executor::Executor(Runtime& rt, const Graph& g, const ExecutorOptions& options)
    : rt_(rt), g_(g), options_(options) {
  plan_ = plan_memory(g, rt.context().limits().max_allocation_size, vk::Allocator::kAlignment);
  const auto& values = g.values();
  // Parameters no node reads (e.g. weights an op replaced by a transposed copy) are not uploaded
  // (nor, when lazy, ever made).
  std::vector<bool> read(values.size(), false);
  for (const Node& n : g.nodes())
    for (int in : n.inputs) read[static_cast<size_t>(g.storage_of(in))] = true;
  own_.resize(values.size());
  for (size_t i = 0; i < values.size(); ++i) {
    const ValueInfo& v = values[i];
    bool own = v.kind == ValueKind::input || (v.kind == ValueKind::param && read[i]) || v.output;
    check(!(v.shape_only && read[i]), "parameter '", v.name, "' has no values (the graph was built to be measured)");
    check(!(v.released && read[i]), "parameter '", v.name,
          "': its values were released after an earlier upload (a graph uploads once)");
    if (!own) continue;
    own_[i] = vk::Buffer(rt.allocator(), value_bytes(v), v.name);
    if (v.kind == ValueKind::param) parameter_bytes_ += value_bytes(v);
    if (v.kind != ValueKind::param) {
      HostLink link;
      if (!own_[i].mapped()) link.staging = vk::Buffer(rt.allocator(), value_bytes(v), v.name + " (staging)", true);
      links_.emplace(static_cast<int>(i), std::move(link));
    }
  }
  for (size_t a = 0; a < plan_.arena_bytes.size(); ++a)
    arenas_.emplace_back(rt.allocator(), plan_.arena_bytes[a], "activations (arena " + std::to_string(a) + ")");
  upload_parameters();
  record();
}

Executor::~Executor() {
  // the events the prewarmer may still look at die with the programs
  if (vk::KernelWarmer* w = rt_.warmer()) w->forget(kernel_progress());
}

TensorRef Executor::ref(int value) const {
  int s = g_.storage_of(value);
  const ValueInfo& v = g_.value(value);
  TensorRef r;
  r.shape = v.shape;
  r.dtype = v.dtype;
  if (own_[s]) {
    r.buffer = own_[s].buffer();
    r.offset = own_[s].offset();
  } else {
    const auto& arena = arenas_.at(static_cast<size_t>(plan_.arena[s]));
    r.buffer = arena.buffer();
    r.offset = arena.offset() + plan_.offset[s];
  }
  return r;
}

void Executor::upload_parameters() {
  const auto& values = g_.values();
  // Devices without mappable memory: stage in batches of up to 64 MiB.
  const uint64_t batch = 64ull << 20;
  std::vector<size_t> pending;
  uint64_t pending_bytes = 0;
  auto flush = [&]() {
    if (pending.empty()) return;
    vk::Buffer staging(rt_.allocator(), pending_bytes, "parameter upload", true);
    vk::Program p(rt_.context());
    p.begin();
    uint64_t at = 0;
    for (size_t i : pending) {
      uint64_t b = value_bytes(values[i]);
      g_.with_param_values(static_cast<int>(i), [&](const std::vector<float>& data) {
        encode(data, values[i].dtype, staging.mapped() + at);
      });
      p.copy(staging.buffer(), staging.offset() + at, own_[i].buffer(), own_[i].offset(), b);
      at += (b + 255) / 256 * 256;
    }
    p.end();
    p.run();
    pending.clear();
    pending_bytes = 0;
  };
  for (size_t i = 0; i < values.size(); ++i) {
    if (values[i].kind != ValueKind::param || !own_[i]) continue;
    if (own_[i].mapped()) {
      g_.with_param_values(static_cast<int>(i),
                           [&](const std::vector<float>& data) { encode(data, values[i].dtype, own_[i].mapped()); });
      continue;
    }
    uint64_t b = (value_bytes(values[i]) + 255) / 256 * 256;
    if (pending_bytes + b > batch) flush();
    pending.push_back(i);
    pending_bytes += b;
  }
  flush();
}

void Executor::record() {
  const std::vector<bool> hoisted = g_.hoisted_nodes();
  for (bool h : hoisted) hoisted_count_ += h ? 1 : 0;
  auto begin = [&](vk::Program& p, bool held, bool timing) {
    p.begin(timing);
    if (rt_.warmer()) p.track_progress();
    for (auto& [id, link] : links_)
      if (link.staging && g_.value(id).kind == ValueKind::input && g_.value(id).held == held)
        p.copy(link.staging.buffer(), link.staging.offset(), own_[id].buffer(), own_[id].offset(),
               value_bytes(g_.value(id)));
  };
  if (hoisted_count_ > 0) {
    prologue_ = std::make_unique<vk::Program>(rt_.context());
    begin(*prologue_, true, false);
  }
  program_ = std::make_unique<vk::Program>(rt_.context());
  begin(*program_, false, options_.timing);
  Dispatcher every_run(rt_.context(), rt_.pipelines(), *program_);
  std::optional<Dispatcher> once;
  if (prologue_) once.emplace(rt_.context(), rt_.pipelines(), *prologue_);
  for (size_t k = 0; k < g_.nodes().size(); ++k) {
    const Node& n = g_.nodes()[k];
    std::vector<TensorRef> inputs;
    for (int in : n.inputs) inputs.push_back(ref(in));
    TensorRef out = ref(n.output);
    n.op->record(hoisted[k] ? *once : every_run, inputs, out);
    flops_ += n.op->flops(inputs, out);
  }
  if (prologue_) prologue_->end();
  for (auto& [id, link] : links_)
    if (link.staging && g_.value(id).output)
      program_->copy(own_[id].buffer(), own_[id].offset(), link.staging.buffer(), link.staging.offset(),
                     value_bytes(g_.value(id)));
  program_->end();
  rt_.pipelines().save();
  if (vk::KernelWarmer* w = rt_.warmer()) w->warm(kernel_uses(), kernel_progress());
}

std::vector<VkEvent> Executor::kernel_progress() const {
  std::vector<VkEvent> events;
  if (prologue_) events = prologue_->kernel_progress();
  if (program_) events.insert(events.end(), program_->kernel_progress().begin(), program_->kernel_progress().end());
  return events;
}

std::vector<vk::KernelUse> Executor::kernel_uses() const {
  std::vector<vk::KernelUse> uses;
  if (prologue_) uses = prologue_->kernel_uses();
  uses.insert(uses.end(), program_->kernel_uses().begin(), program_->kernel_uses().end());
  return uses;
}

void Executor::set_input(const std::string& name, std::span<const float> data) {
  int id = g_.find(name);
  check(id >= 0 && g_.value(id).kind == ValueKind::input, "set_input: the graph has no input named '", name, "'");
  const ValueInfo& v = g_.value(id);
  check(static_cast<int64_t>(data.size()) == numel(v.shape), "set_input '", name, "': ", data.size(),
        " values for shape ", v.shape);
  const HostLink& link = links_.at(id);
  uint8_t* dst = link.staging ? link.staging.mapped() : own_[id].mapped();
  if (!v.held) {
    encode(data, v.dtype, dst);
    return;
  }
  // a held input: the prologue reruns only when its bits change
  std::vector<uint8_t> bytes(value_bytes(v));
  encode(data, v.dtype, bytes.data());
  if (!prologue_stale_ && std::memcmp(bytes.data(), dst, bytes.size()) == 0) return;
  std::memcpy(dst, bytes.data(), bytes.size());
  prologue_stale_ = true;
}

void Executor::run() {
  if (prologue_ && prologue_stale_) {
    prologue_->run();
    ++prologue_runs_;
    prologue_stale_ = false;
  }
  program_->run();
  if (!ran_) {
    ran_ = true;
    if (vk::KernelWarmer* w = rt_.warmer()) w->ran(kernel_uses());
  }
}

HostTensor Executor::read(const std::string& name) const {
  int id = g_.find(name);
  check(id >= 0 && links_.count(id), "read: the graph has no input or output named '", name, "'");
  const ValueInfo& v = g_.value(id);
  const HostLink& link = links_.at(id);
  HostTensor t(v.shape);
  decode(link.staging ? link.staging.mapped() : own_[id].mapped(), v.dtype, t.data);
  return t;
}

uint64_t Executor::device_bytes() const {
  uint64_t s = 0;
  for (const auto& b : own_) s += b ? b.size() : 0;
  for (const auto& b : arenas_) s += b.size();
  return s;
}

}  // namespace diffcalib
