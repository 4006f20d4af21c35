#include "engine/graph/graph.h"

#include "engine/error.h"

namespace diffcalib {

const Shape& Value::shape() const { return g_->value(id_).shape; }
DType Value::dtype() const { return g_->value(id_).dtype; }
int64_t Value::dim(int i) const {
  const Shape& s = shape();
  int r = static_cast<int>(s.size());
  if (i < 0) i += r;
  check(i >= 0 && i < r, "dimension ", i, " of a rank-", r, " tensor");
  return s[static_cast<size_t>(i)];
}

static void check_shape(const std::string& what, const Shape& shape) {
  check(!shape.empty() && shape.size() <= 6, what, ": rank ", shape.size(), " is not supported (1..6)");
  for (int64_t d : shape) check(d > 0, what, ": shape ", shape, " has a non-positive dimension");
}

Value Graph::input(const std::string& name, const Shape& shape, DType dtype) {
  check_shape("input '" + name + "'", shape);
  check(find(name) < 0, "graph: a value named '", name, "' already exists");
  ValueInfo v;
  v.name = name;
  v.shape = shape;
  v.dtype = dtype;
  v.kind = ValueKind::input;
  values_.push_back(std::move(v));
  return {this, static_cast<int>(values_.size() - 1)};
}

void Graph::hold_input(Value v) {
  check(v.graph() == this, "hold_input: the value belongs to another graph");
  check(value(v.id()).kind == ValueKind::input, "hold_input: '", value(v.id()).name, "' is not an input");
  value(v.id()).held = true;
}

std::vector<bool> Graph::hoisted_nodes() const {
  std::vector<bool> constant(values_.size(), false), hoisted(nodes_.size(), false);
  for (size_t i = 0; i < values_.size(); ++i)
    constant[i] = values_[i].kind == ValueKind::param || (values_[i].kind == ValueKind::input && values_[i].held);
  for (size_t k = 0; k < nodes_.size(); ++k) {  // nodes are in order: producers first
    const Node& n = nodes_[k];
    bool all = !n.inputs.empty();
    for (int in : n.inputs) all = all && constant[static_cast<size_t>(storage_of(in))];
    hoisted[k] = all;
    if (all) constant[static_cast<size_t>(n.output)] = true;
  }
  return hoisted;
}

namespace {

ValueInfo param_info(const std::string& name, const Shape& shape, DType dtype) {
  check_shape("parameter '" + name + "'", shape);
  ValueInfo v;
  v.name = name;
  v.shape = shape;
  v.dtype = dtype;
  v.kind = ValueKind::param;
  return v;
}

}  // namespace

Value Graph::param(const std::string& name, const Shape& shape, std::vector<float> data, DType dtype) {
  ValueInfo v = param_info(name, shape, dtype);
  check(static_cast<int64_t>(data.size()) == numel(shape), "parameter '", name, "': ", data.size(),
        " values for shape ", shape);
  v.data = std::move(data);
  values_.push_back(std::move(v));
  return {this, static_cast<int>(values_.size() - 1)};
}

Value Graph::shape_only_param(const std::string& name, const Shape& shape, DType dtype) {
  ValueInfo v = param_info(name, shape, dtype);
  v.shape_only = true;
  values_.push_back(std::move(v));
  return {this, static_cast<int>(values_.size() - 1)};
}

Value Graph::lazy_param(const std::string& name, const Shape& shape, std::function<std::vector<float>()> source,
                        DType dtype) {
  ValueInfo v = param_info(name, shape, dtype);
  check(static_cast<bool>(source), "parameter '", name, "': no source of values");
  v.source = std::move(source);
  values_.push_back(std::move(v));
  return {this, static_cast<int>(values_.size() - 1)};
}

void Graph::with_param_values(int id, const std::function<void(const std::vector<float>&)>& f) const {
  const ValueInfo& v = value(id);
  check(v.kind == ValueKind::param, "internal: '", v.name, "' is not a parameter");
  check(!v.shape_only, "parameter '", v.name, "' has no values (the graph was built to be measured)");
  check(!v.released, "parameter '", v.name, "': its values were released after upload (a graph uploads once)");
  if (!v.source) return f(v.data);
  const std::vector<float> made = v.source();
  check(static_cast<int64_t>(made.size()) == numel(v.shape), "parameter '", v.name, "': ", made.size(),
        " values for shape ", v.shape);
  f(made);
}

uint64_t Graph::release_parameter_values() {
  uint64_t freed = 0;
  for (ValueInfo& v : values_) {
    if (v.kind != ValueKind::param || v.shape_only) continue;
    freed += v.data.size() * sizeof(float);
    std::vector<float>().swap(v.data);
    v.source = nullptr;
    v.released = true;
  }
  return freed;
}

uint64_t Graph::parameter_host_bytes() const {
  uint64_t bytes = 0;
  for (const ValueInfo& v : values_)
    if (v.kind == ValueKind::param) bytes += v.data.size() * sizeof(float);
  return bytes;
}

Value Graph::reshape(Value v, const Shape& shape) {
  check(v.graph() == this, "reshape: value from another graph");
  check_shape("reshape", shape);
  check(numel(shape) == numel(v.shape()), "reshape: ", v.shape(), " to ", shape, " changes the element count");
  ValueInfo a;
  a.name = value(v.id()).name + ".reshape";
  a.shape = shape;
  a.dtype = v.dtype();
  a.kind = ValueKind::alias;
  a.alias_of = storage_of(v.id());
  values_.push_back(std::move(a));
  return {this, static_cast<int>(values_.size() - 1)};
}

Value Graph::add(std::unique_ptr<Op> op, std::vector<Value> inputs, const Shape& shape, DType dtype) {
  check_shape(op->name() + " output", shape);
  Node n;
  for (const Value& v : inputs) {
    check(v.graph() == this, op->name(), ": input from another graph");
    n.inputs.push_back(v.id());
  }
  ValueInfo out;
  out.name = op->name() + "#" + std::to_string(nodes_.size());
  out.shape = shape;
  out.dtype = dtype;
  out.kind = ValueKind::intermediate;
  out.producer = static_cast<int>(nodes_.size());
  values_.push_back(std::move(out));
  n.output = static_cast<int>(values_.size() - 1);
  n.op = std::move(op);
  nodes_.push_back(std::move(n));
  return {this, nodes_.back().output};
}

void Graph::mark_output(Value v, const std::string& name) {
  check(v.graph() == this, "mark_output: value from another graph");
  int id = v.id();
  check(find(name) < 0 || find(name) == id, "graph: a value named '", name, "' already exists");
  ValueInfo& info = value(id);
  check(info.kind == ValueKind::intermediate, "mark_output: '", name, "' must be the result of an op");
  info.output = true;
  info.name = name;
}

int Graph::find(const std::string& name) const {
  for (size_t i = 0; i < values_.size(); ++i)
    if (values_[i].name == name) return static_cast<int>(i);
  return -1;
}

int Graph::storage_of(int id) const {
  while (values_.at(id).kind == ValueKind::alias) id = values_[id].alias_of;
  return id;
}

}  // namespace diffcalib
