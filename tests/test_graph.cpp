// A graph of many ops (an SD-2.1 resnet block and transformer block at small
// size): the planner must reuse memory, a replay must reproduce the first run bit
// for bit, inputs change without re-recording, and the result matches the CPU.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <random>
#include <thread>

#include "engine/error.h"
#include "engine/graph/planner.h"
#include "engine/ops/ops.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;

namespace {

constexpr int64_t B = 2, C = 64, H = 8, W = 8, T = 3, CTX = 48, TEMB = 96, HEADS = 2;

struct Weights {
  std::map<std::string, HostTensor> w;
  std::mt19937 rng{7};
  const HostTensor& get(const std::string& name, const Shape& s, float scale = 0.2f) {
    auto it = w.find(name);
    if (it == w.end()) it = w.emplace(name, random_tensor(s, rng, -scale, scale)).first;
    return it->second;
  }
};

// The same blocks on the device (Value) and on the CPU (HostTensor), weight names as diffusers'.
struct DeviceBlocks {
  Graph& g;
  Weights& w;
  Value p(const std::string& n, const Shape& s, float scale = 0.2f) { return g.param(n, w.get(n, s, scale), DType::f32); }

  Value resnet(Value x, Value temb) {
    Value h = ops::group_norm(x, 32, p("norm1.weight", {C}, 1), p("norm1.bias", {C}), 1e-5f, true);
    h = ops::conv2d(h, p("conv1.weight", {C, C, 3, 3}, 0.05f), p("conv1.bias", {C}), ops::Conv2dParams::same(3));
    Value t = ops::linear(ops::silu(temb), p("time_emb_proj.weight", {C, TEMB}), p("time_emb_proj.bias", {C}));
    h = ops::add(h, g.reshape(t, {B, C, 1, 1}));
    h = ops::group_norm(h, 32, p("norm2.weight", {C}, 1), p("norm2.bias", {C}), 1e-5f, true);
    return ops::conv2d(h, p("conv2.weight", {C, C, 3, 3}, 0.05f), p("conv2.bias", {C}), ops::Conv2dParams::same(3), x, 1.0f);
  }
  Value attn(const std::string& pre, Value x, Value ctx, int64_t kv_dim, Value residual) {
    Value q = ops::linear(x, p(pre + ".to_q.weight", {C, C}));
    Value k = ops::linear(ctx, p(pre + ".to_k.weight", {C, kv_dim}));
    Value v = ops::linear(ctx, p(pre + ".to_v.weight", {C, kv_dim}));
    Value a = ops::attention(q, k, v, HEADS);
    return ops::linear(a, p(pre + ".to_out.0.weight", {C, C}), p(pre + ".to_out.0.bias", {C}), residual);
  }
  Value transformer(Value x, Value ctx) {
    Value h = ops::group_norm(x, 32, p("norm.weight", {C}, 1), p("norm.bias", {C}), 1e-6f);
    h = ops::linear_from_channels(h, p("proj_in.weight", {C, C}), p("proj_in.bias", {C}));
    Value n = ops::layer_norm(h, p("norm1.weight", {C}, 1), p("norm1.bias", {C}), 1e-5f);
    h = attn("attn1", n, n, C, h);
    n = ops::layer_norm(h, p("norm2.weight", {C}, 1), p("norm2.bias", {C}), 1e-5f);
    h = attn("attn2", n, ctx, CTX, h);
    n = ops::layer_norm(h, p("norm3.weight", {C}, 1), p("norm3.bias", {C}), 1e-5f);
    Value ff = ops::geglu(ops::linear(n, p("ff.net.0.proj.weight", {8 * C, C}), p("ff.net.0.proj.bias", {8 * C})));
    h = ops::linear(ff, p("ff.net.2.weight", {C, 4 * C}), p("ff.net.2.bias", {C}), h);
    return ops::linear_to_channels(h, p("proj_out.weight", {C, C}), p("proj_out.bias", {C}), x, H, W);
  }
};

struct HostBlocks {
  Weights& w;
  const HostTensor& p(const std::string& n) { return w.w.at(n); }
  HostTensor lin(const HostTensor& x, const std::string& n, bool bias, const HostTensor* res = nullptr) {
    return ops::ref::linear(x, p(n + ".weight"), bias ? &p(n + ".bias") : nullptr, res);
  }
  HostTensor resnet(const HostTensor& x, const HostTensor& temb) {
    HostTensor h = ops::ref::group_norm(x, 32, p("norm1.weight"), p("norm1.bias"), 1e-5f, true);
    h = ops::ref::conv2d(h, p("conv1.weight"), &p("conv1.bias"), ops::Conv2dParams::same(3));
    HostTensor t = lin(ops::ref::unary(ops::UnaryOp::silu, temb), "time_emb_proj", true);
    t.shape = {B, C, 1, 1};
    h = ops::ref::binary(ops::BinaryOp::add, h, t);
    h = ops::ref::group_norm(h, 32, p("norm2.weight"), p("norm2.bias"), 1e-5f, true);
    return ops::ref::conv2d(h, p("conv2.weight"), &p("conv2.bias"), ops::Conv2dParams::same(3), &x, 1.0f);
  }
  HostTensor attn(const std::string& pre, const HostTensor& x, const HostTensor& ctx, const HostTensor& res) {
    HostTensor a = ops::ref::attention(lin(x, pre + ".to_q", false), lin(ctx, pre + ".to_k", false),
                                       lin(ctx, pre + ".to_v", false), HEADS);
    return lin(a, pre + ".to_out.0", true, &res);
  }
  HostTensor transformer(const HostTensor& x, const HostTensor& ctx) {
    using ops::BinaryOp;
    HostTensor h = ops::ref::group_norm(x, 32, p("norm.weight"), p("norm.bias"), 1e-6f, false);
    h = lin(ops::ref::channels_to_tokens(h), "proj_in", true);
    HostTensor n = ops::ref::layer_norm(h, p("norm1.weight"), p("norm1.bias"), 1e-5f);
    h = attn("attn1", n, n, h);
    n = ops::ref::layer_norm(h, p("norm2.weight"), p("norm2.bias"), 1e-5f);
    h = attn("attn2", n, ctx, h);
    n = ops::ref::layer_norm(h, p("norm3.weight"), p("norm3.bias"), 1e-5f);
    HostTensor ff = ops::ref::geglu(lin(n, "ff.net.0.proj", true));
    h = lin(ff, "ff.net.2", true, &h);
    HostTensor out = lin(h, "proj_out", true);
    return ops::ref::binary(BinaryOp::add, ops::ref::tokens_to_channels(out, H, W), x);
  }
};

class GraphTest : public VulkanTest {};

// The resnet + transformer block graph both graph tests run: inputs x, temb, ctx; output y.
// With hold_ctx, ctx is a held input (Graph::hold_input).
void build_blocks(Graph& g, Weights& w, bool hold_ctx = false) {
  DeviceBlocks dev{g, w};
  Value x = g.input("x", {B, C, H, W});
  Value temb = g.input("temb", {B, TEMB});
  Value ctx = g.input("ctx", {B, T, CTX});
  if (hold_ctx) g.hold_input(ctx);
  g.mark_output(dev.transformer(dev.resnet(x, temb), ctx), "y");
}

}  // namespace

TEST_F(GraphTest, ResnetAndTransformerBlocks) {
  Weights w;
  Graph g;
  build_blocks(g, w);
  EXPECT_GT(g.nodes().size(), 25u);

  std::mt19937 rng(3);
  HostTensor hx = random_tensor({B, C, H, W}, rng), ht = random_tensor({B, TEMB}, rng), hc = random_tensor({B, T, CTX}, rng);
  Executor ex(runtime(), g);
  EXPECT_LT(ex.plan().planned_bytes(), ex.plan().activation_bytes) << "the planner must reuse memory";
  EXPECT_LT(ex.program().barriers(), ex.program().dispatches()) << "independent dispatches need no barrier";
  ex.set_input("x", hx.data);
  ex.set_input("temb", ht.data);
  ex.set_input("ctx", hc.data);
  ex.run();
  HostTensor first = ex.read("y");
  ex.run();
  HostTensor second = ex.read("y");
  EXPECT_EQ(first.data, second.data) << "a replay must be bit-identical";

  HostBlocks host{w};
  HostTensor want = host.transformer(host.resnet(hx, ht), hc);
  expect_close(first, want, 1e-5, 1e-5, "resnet + transformer block");

  // New inputs, same recorded command buffer.
  HostTensor hx2 = random_tensor({B, C, H, W}, rng);
  ex.set_input("x", hx2.data);
  ex.run();
  expect_close(ex.read("y"), host.transformer(host.resnet(hx2, ht), hc), 1e-5, 1e-5, "after changing an input");
}

// A held input's nodes (the cross attention's K and V projections of ctx) run in
// the prologue, once per change of ctx: their results must survive the other
// nodes' reuse of memory across runs, and the output is the same bits as without.
TEST_F(GraphTest, HeldInputsRunTheirNodesOnlyWhenTheyChange) {
  Weights w;
  Graph plain, held;
  build_blocks(plain, w);
  build_blocks(held, w, true);
  const std::vector<bool> none = plain.hoisted_nodes();
  EXPECT_EQ(std::count(none.begin(), none.end(), true), 0);
  std::mt19937 rng(4);
  HostTensor hx = random_tensor({B, C, H, W}, rng), ht = random_tensor({B, TEMB}, rng);
  HostTensor hc = random_tensor({B, T, CTX}, rng), hx2 = random_tensor({B, C, H, W}, rng);
  HostTensor hc2 = random_tensor({B, T, CTX}, rng);
  Executor ref(runtime(), plain), ex(runtime(), held);
  EXPECT_EQ(ex.hoisted_nodes(), 2u) << "attn2's to_k and to_v";
  auto run = [](Executor& e, const HostTensor& x, const HostTensor& t, const HostTensor& c) {
    e.set_input("x", x.data);
    e.set_input("temb", t.data);
    e.set_input("ctx", c.data);
    e.run();
    return e.read("y");
  };
  HostBlocks host{w};
  HostTensor first = run(ex, hx, ht, hc);
  EXPECT_EQ(ex.prologue_runs(), 1u);
  EXPECT_EQ(first.data, run(ref, hx, ht, hc).data) << "hoisting must not change a bit";
  expect_close(first, host.transformer(host.resnet(hx, ht), hc), 1e-5, 1e-5, "held ctx");
  // new x, the same ctx (set again, same bits): the prologue's K and V are reused
  for (int i = 0; i < 2; ++i) {
    HostTensor y = run(ex, hx2, ht, hc);
    EXPECT_EQ(ex.prologue_runs(), 1u) << "ctx did not change";
    EXPECT_EQ(y.data, run(ref, hx2, ht, hc).data) << "run " << i << " after the prologue";
  }
  // a new ctx reruns the prologue
  HostTensor y2 = run(ex, hx, ht, hc2);
  EXPECT_EQ(ex.prologue_runs(), 2u);
  EXPECT_EQ(y2.data, run(ref, hx, ht, hc2).data);
  expect_close(y2, host.transformer(host.resnet(hx, ht), hc2), 1e-5, 1e-5, "after changing ctx");
}

// Only inputs can be held.
TEST(Graph, HoldInputRefusesOtherValues) {
  Graph g;
  Value p = g.param("p", {4}, std::vector<float>(4, 1.0f), DType::f32);
  EXPECT_THROW(g.hold_input(p), Error);
}

// The documented thread-safety contract: one Runtime shared by threads, one
// Executor per thread. Four threads build, upload and replay their own executors
// of the same graph at once; each matches the single-threaded result bit for bit.
TEST_F(GraphTest, ThreadsShareARuntimeWithAnExecutorEach) {
  Weights w;
  Graph g;
  build_blocks(g, w);
  std::mt19937 rng(11);
  std::vector<std::array<HostTensor, 3>> inputs;
  for (int i = 0; i < 4; ++i)
    inputs.push_back({random_tensor({B, C, H, W}, rng), random_tensor({B, TEMB}, rng), random_tensor({B, T, CTX}, rng)});
  auto run = [&](const std::array<HostTensor, 3>& in) {
    Executor ex(runtime(), g);
    ex.set_input("x", in[0].data);
    ex.set_input("temb", in[1].data);
    ex.set_input("ctx", in[2].data);
    std::vector<float> out;
    for (int rep = 0; rep < 3; ++rep) {
      ex.run();
      out = ex.read("y").data;
    }
    return out;
  };
  std::vector<std::vector<float>> sequential, threaded(4);
  for (const auto& in : inputs) sequential.push_back(run(in));
  std::vector<std::thread> threads;
  for (int i = 0; i < 4; ++i) threads.emplace_back([&, i] { threaded[static_cast<size_t>(i)] = run(inputs[static_cast<size_t>(i)]); });
  for (auto& t : threads) t.join();
  for (int i = 0; i < 4; ++i) EXPECT_EQ(threaded[static_cast<size_t>(i)], sequential[static_cast<size_t>(i)]) << "thread " << i;
}

TEST(Planner, DisjointLifetimesShareAndOverlappingOnesDoNot) {
  Graph g;
  Value x = g.input("x", {1024});
  Value a = ops::scale(x, 2);   // a dies at c
  Value b = ops::scale(a, 2);
  Value c = ops::add(a, b);     // a, b alive together here
  Value d = ops::scale(c, 2);
  Value e = ops::scale(d, 2);
  g.mark_output(e, "e");
  MemoryPlan p = plan_memory(g, 1 << 30);
  auto span = [&](Value v) { return std::pair(p.offset[v.id()], p.offset[v.id()] + 4096); };
  auto overlap = [&](Value u, Value v) {
    auto [a0, a1] = span(u);
    auto [b0, b1] = span(v);
    return p.arena[u.id()] == p.arena[v.id()] && a0 < b1 && b0 < a1;
  };
  EXPECT_FALSE(overlap(a, b));
  EXPECT_FALSE(overlap(a, c));
  EXPECT_FALSE(overlap(b, c));
  EXPECT_FALSE(overlap(c, d));
  EXPECT_EQ(p.arena[e.id()], MemoryPlan::kOwn);
  EXPECT_EQ(p.activation_bytes, 4u * 4096u);
  EXPECT_EQ(p.planned_bytes(), 3u * 4096u);  // a, b and c are alive at once
}

TEST(Executor, OutOfDeviceMemoryIsAClearError) {
  RuntimeOptions o;
  o.max_device_memory = 1 << 20;
  o.context.cache_dir = "-";
  Runtime small(o);
  Graph g;
  Value x = g.input("x", {2, 1024, 1024});  // 8 MiB
  g.mark_output(ops::scale(x, 2.0f), "y");
  try {
    Executor ex(small, g);
    FAIL() << "expected out of memory";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("out of device memory"), std::string::npos) << e.what();
  }
}

// Dispatches are kept until the program ends and written then (their pipelines
// compile meanwhile): a chain whose result depends on its dispatches running in
// order gives the CPU's result, and a timed run labels each dispatch in graph order.
TEST(Executor, TimedRunLabelsEveryDispatchInOrder) {
  Graph g;
  Value x = g.input("x", {3, 100});
  g.mark_output(ops::scale(ops::gelu(ops::scale(ops::silu(ops::scale(x, 2.0f)), -3.0f)), 0.5f), "y");
  std::mt19937 rng(9);
  HostTensor hx = random_tensor({3, 100}, rng);
  using ops::UnaryOp;
  const HostTensor want = ops::ref::unary(
      UnaryOp::scale,
      ops::ref::unary(UnaryOp::gelu,
                      ops::ref::unary(UnaryOp::scale,
                                      ops::ref::unary(UnaryOp::silu, ops::ref::unary(UnaryOp::scale, hx, 2.0f)), -3.0f)),
      0.5f);
  ExecutorOptions timed;
  timed.timing = true;
  std::vector<float> untimed_out;
  for (bool timing : {false, true}) {
    Executor ex(runtime(), g, timing ? timed : ExecutorOptions{});
    ex.set_input("x", hx.data);
    ex.run();
    HostTensor y = ex.read("y");
    expect_close(y, want, 1e-5, 1e-5, timing ? "timed" : "untimed");
    if (!timing) {
      untimed_out = y.data;
      EXPECT_TRUE(ex.timings().empty());
      continue;
    }
    EXPECT_EQ(y.data, untimed_out) << "timestamps change the result";
    const auto t = ex.timings();
    const std::vector<std::string> want_labels{"scale", "silu", "scale", "gelu", "scale"};
    ASSERT_EQ(t.size(), want_labels.size());
    for (size_t i = 0; i < t.size(); ++i) {
      EXPECT_EQ(t[i].first, want_labels[i]) << "dispatch " << i;
      EXPECT_GE(t[i].second, 0.0) << "dispatch " << i;
    }
  }
}

TEST(Executor, UnknownInputsAndWrongSizesAreRejected) {
  Graph g;
  Value x = g.input("x", {4});
  g.mark_output(ops::scale(x, 2.0f), "y");
  Executor ex(runtime(), g);
  std::vector<float> three(3), four(4);
  EXPECT_THROW(ex.set_input("nope", four), Error);
  EXPECT_THROW(ex.set_input("x", three), Error);
  EXPECT_THROW(ex.read("nope"), Error);
}

// Devices whose memory the host cannot map (discrete GPUs) upload parameters and
// inputs and download outputs through staging buffers and recorded copies.
TEST(Executor, StagingTransfersGiveTheSameResults) {
  RuntimeOptions o;
  o.staging_transfers = true;
  o.context.validation = runtime().context().validation_enabled();
  o.context.cache_dir = "-";
  Runtime staged(o);
  ASSERT_FALSE(staged.allocator().device_memory_mappable());
  std::mt19937 rng(5);
  Graph g;
  HostTensor w = random_tensor({24, 16}, rng), x = random_tensor({3, 16}, rng), x2 = random_tensor({3, 16}, rng);
  HostTensor b = random_tensor({24}, rng);
  // an eager weight and a lazy bias: both kinds of parameter go through the staging copies
  g.mark_output(ops::linear(g.input("x", {3, 16}), g.param("w", w, DType::f16),
                            g.lazy_param("b", b.shape, [&] { return b.data; }, DType::f16)),
                "y");
  Executor ex(staged, g);
  ex.set_input("x", x.data);
  ex.run();
  HostTensor w16 = rounded_to_half(w), b16 = rounded_to_half(b);
  expect_close(ex.read("y"), ops::ref::linear(x, w16, &b16, nullptr), 1e-3, 1e-5, "staged run");
  ex.set_input("x", x2.data);
  ex.run();
  expect_close(ex.read("y"), ops::ref::linear(x2, w16, &b16, nullptr), 1e-3, 1e-5, "staged replay");
  for (auto& m : staged.context().take_validation_messages()) ADD_FAILURE() << "validation: " << m;
}

// Model weights are lazy parameters: their values are made (read from the
// checkpoint, transformed into a kernel's layout) only as the executor uploads
// them, and dropped from the host once uploaded.
TEST(Executor, LazyParametersAreMadeAtUploadAndReleasedAfter) {
  std::mt19937 rng(11);
  const HostTensor x = random_tensor({1, 16, 16, 16}, rng), w = random_tensor({24, 16, 3, 3}, rng, -0.2f, 0.2f);
  const HostTensor b = random_tensor({24}, rng), want = ops::ref::conv2d(x, w, &b, ops::Conv2dParams::same(3));
  int made = 0;
  Graph g;
  g.set_cpu_kernels(runtime().context().cpu_kernels());  // CPU devices read a transformed copy of w
  Value wv = g.lazy_param("w", w.shape, [&] { return ++made, w.data; }, DType::f32);
  g.mark_output(ops::conv2d(g.input("x", x.shape), wv, g.param("b", b, DType::f32), ops::Conv2dParams::same(3)),
                "y");
  EXPECT_EQ(made, 0) << "building the graph made the values";
  EXPECT_EQ(g.parameter_host_bytes(), b.data.size() * sizeof(float));  // only the eager bias
  Executor ex(runtime(), g);
  EXPECT_EQ(made, 1) << "the values are made once, as they are uploaded";
  EXPECT_EQ(g.release_parameter_values(), b.data.size() * sizeof(float));
  EXPECT_EQ(g.parameter_host_bytes(), 0u);
  ex.set_input("x", x.data);
  ex.run();  // the weights are on the device: released host values do not matter
  expect_close(ex.read("y"), want, 1e-4, 1e-5, "conv of a lazy weight");
  try {
    Executor again(runtime(), g);
    FAIL() << "a second upload of released parameters";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("released"), std::string::npos) << e.what();
  }
  EXPECT_EQ(made, 1);
}

TEST(Executor, LazyParameterOfTheWrongSizeIsAClearError) {
  Graph g;
  Value w = g.lazy_param("w", {4, 3}, [] { return std::vector<float>(11, 1.0f); }, DType::f32);
  g.mark_output(ops::linear(g.input("x", {2, 3}), w), "y");
  try {
    Executor ex(runtime(), g);
    FAIL() << "expected a size error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("parameter 'w': 11 values for shape"), std::string::npos) << e.what();
  }
}
