// `diffcalib bench --op gemm|geglu|matmul|conv|attention|groupnorm [--shape ...]`: one kernel
// on the device, timed with GPU timestamps, beside OpenBLAS sgemm on the same
// GEMM shape (conv as its implicit GEMM) in the same run. Defaults are SD-2.1
// shapes at 768x768 (96x96 latent).
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <map>
#include <random>
#include <sstream>

#include "apps/commands.h"
#include "apps/options.h"
#include "engine/error.h"
#include "engine/graph/executor.h"
#include "engine/ops/ops.h"
#include "engine/util/stats.h"
#include "calib/solver.h"
#include "engine/diffusion/pipeline.h"
#include <nlohmann/json.hpp>

#ifdef DIFFCALIB_HAVE_BLAS
extern "C" void sgemm_(const char* ta, const char* tb, const int* m, const int* n, const int* k, const float* alpha,
                       const float* a, const int* lda, const float* b, const int* ldb, const float* beta, float* c,
                       const int* ldc);
#endif

namespace diffcalib::app {

namespace {

struct BenchOptions {
  std::string model, processing_res;
  int ensemble = 1, steps = 2;
  double max_device_memory_gib = 0;
  std::string op;
  std::string shape;
  std::string precision = "fp32";
  std::string device;
  int reps = 3;
  bool json = false;
  bool profile = false;
  bool unet_only = false;
  bool random_weights = false;
};

std::vector<int64_t> parse_shape(const std::string& s) {
  std::vector<int64_t> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      size_t used = 0;
      long long v = std::stoll(item, &used);
      check(used == item.size() && v > 0, "");
      out.push_back(v);
    } catch (...) {
      fail("--shape: '", s, "' is not a comma-separated list of positive integers");
    }
  }
  return out;
}

struct Case {
  std::string op;
  // gemm, geglu: M,N,K  matmul: B,M,N,K  conv: B,Ci,H,W,Co,k  attention: B,Nq,Nk,heads,D  groupnorm: B,C,H,W
  std::vector<int64_t> shape;
};

std::vector<Case> default_cases(const std::string& op) {
  std::vector<Case> all = {
      {"gemm", {9216, 320, 320}},   {"gemm", {9216, 2560, 320}}, {"gemm", {9216, 320, 1280}},
      {"gemm", {2304, 640, 640}},   {"gemm", {576, 1280, 1280}}, {"geglu", {9216, 1280, 320}},
      {"conv", {1, 320, 96, 96, 320, 3}},
      {"conv", {1, 640, 48, 48, 640, 3}}, {"conv", {1, 1280, 24, 24, 1280, 3}},
      {"attention", {1, 9216, 9216, 5, 64}}, {"attention", {1, 9216, 2, 5, 64}}, {"attention", {1, 2304, 2304, 10, 64}},
      {"groupnorm", {1, 320, 96, 96}},
  };
  std::vector<Case> out;
  for (auto& c : all)
    if (op.empty() || c.op == op) out.push_back(c);
  return out;
}

struct Result {
  double ms = 0, gflop = 0, bytes = 0, blas_ms = 0;
  double unfused_ms = 0;  // geglu: the projection and the GEGLU as two ops, timed in turn with the fused one
};

double blas_gemm_ms(int64_t M, int64_t N, int64_t K, int reps) {
#ifdef DIFFCALIB_HAVE_BLAS
  std::vector<float> a(static_cast<size_t>(M * K), 0.5f), b(static_cast<size_t>(K * N), 0.25f), c(static_cast<size_t>(M * N));
  int m = static_cast<int>(N), n = static_cast<int>(M), k = static_cast<int>(K);  // column-major view of row-major C
  float one = 1, zero = 0;
  std::vector<double> times;
  for (int r = 0; r < reps + 1; ++r) {
    auto t0 = std::chrono::steady_clock::now();
    sgemm_("N", "N", &m, &n, &k, &one, b.data(), &m, a.data(), &k, &zero, c.data(), &m);
    auto t1 = std::chrono::steady_clock::now();
    if (r) times.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
  }
  return util::median_of(times);
#else
  (void)M, (void)N, (void)K, (void)reps;
  return 0;
#endif
}

// The elements a case's operands and output hold, once its --shape has the op's
// arity (checked here, so a bad --shape fails before any output).
double case_elements(const Case& c) {
  const auto& s = c.shape;
  auto d = [&](size_t i) { return static_cast<double>(s[i]); };
  if (c.op == "gemm") {
    check(s.size() == 3, "gemm --shape is M,N,K");
    return d(0) * d(2) + d(1) * d(2) + d(0) * d(1);
  }
  if (c.op == "geglu") {
    check(s.size() == 3, "geglu --shape is M,N,K (x [M, K], projection to 2N, N outputs)");
    return d(0) * d(2) + 2 * d(1) * d(2) + 2 * d(1) + 2 * d(0) * d(1);  // the unfused graph's
  }
  if (c.op == "matmul") {
    check(s.size() == 4, "matmul --shape is B,M,N,K");
    return d(0) * (d(1) * d(3) + d(3) * d(2) + d(1) * d(2));
  }
  if (c.op == "conv") {
    check(s.size() == 6, "conv --shape is B,Ci,H,W,Co,k");
    return d(0) * d(1) * d(2) * d(3) + d(4) * d(1) * d(5) * d(5) + d(0) * d(4) * d(2) * d(3);
  }
  if (c.op == "attention") {
    check(s.size() == 5, "attention --shape is B,Nq,Nk,heads,D");
    return d(0) * (2 * d(1) + 2 * d(2)) * d(3) * d(4) + d(0) * d(3) * d(1) * std::min(d(2), double{1 << 24});
  }
  if (c.op == "groupnorm") {
    check(s.size() == 4, "groupnorm --shape is B,C,H,W");
    return 2 * d(0) * d(1) * d(2) * d(3);
  }
  fail("--op must be gemm, geglu, matmul, conv, attention or groupnorm, not '", c.op, "'");
}

// One case's graph with random inputs (seeded, so two builds of a case see the same
// values), its --shape checked by case_elements; `unfused`: geglu as linear + geglu. Sets the GEMM shape OpenBLAS is timed on
// and the bytes a memory-bound op moves.
struct Built {
  std::unique_ptr<Graph> g;
  std::map<std::string, std::vector<float>> feed;
  int64_t gm = 0, gn = 0, gk = 0;
  double bytes = 0;
};

Built build_case(Runtime& rt, const Case& c, DType dt, bool unfused) {
  Built b;
  b.g = std::make_unique<Graph>(dt);
  Graph& g = *b.g;
  g.set_kernels(rt.context().kernels());
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(-1, 1);
  auto rnd = [&](const Shape& s) {
    std::vector<float> v(static_cast<size_t>(numel(s)));
    for (auto& x : v) x = u(rng);
    return v;
  };
  auto input = [&](const std::string& n, const Shape& s) {
    b.feed[n] = rnd(s);
    return g.input(n, s, dt);
  };
  const auto& s = c.shape;
  Value out;
  if (c.op == "gemm") {
    out = ops::linear(input("x", {s[0], s[2]}), g.param("w", {s[1], s[2]}, rnd({s[1], s[2]}), dt));
    b.gm = s[0], b.gn = s[1], b.gk = s[2];
  } else if (c.op == "geglu") {
    Value x = input("x", {s[0], s[2]});
    Value w = g.param("w", {2 * s[1], s[2]}, rnd({2 * s[1], s[2]}), dt);
    Value bias = g.param("b", {2 * s[1]}, rnd({2 * s[1]}), dt);
    out = unfused ? ops::geglu(ops::linear(x, w, bias)) : ops::linear_geglu(x, w, bias);
    b.gm = s[0], b.gn = 2 * s[1], b.gk = s[2];
  } else if (c.op == "matmul") {
    out = ops::matmul(input("a", {s[0], s[1], s[3]}), g.param("b", {s[0], s[3], s[2]}, rnd({s[0], s[3], s[2]}), dt));
  } else if (c.op == "conv") {
    out = ops::conv2d(input("x", {s[0], s[1], s[2], s[3]}),
                      g.param("w", {s[4], s[1], s[5], s[5]}, rnd({s[4], s[1], s[5], s[5]}), dt),
                      g.param("b", {s[4]}, rnd({s[4]}), dt), ops::Conv2dParams::same(static_cast<int>(s[5])));
    b.gm = s[4], b.gn = s[0] * s[2] * s[3], b.gk = s[1] * s[5] * s[5];
  } else if (c.op == "attention") {
    out = ops::attention(input("q", {s[0], s[1], s[3] * s[4]}), input("k", {s[0], s[2], s[3] * s[4]}),
                         input("v", {s[0], s[2], s[3] * s[4]}), static_cast<int>(s[3]));
  } else if (c.op == "groupnorm") {
    out = ops::group_norm(input("x", {s[0], s[1], s[2], s[3]}), 32, g.param("g", {s[1]}, rnd({s[1]}), DType::f32),
                          g.param("b", {s[1]}, rnd({s[1]}), DType::f32), 1e-5f, true);
    b.bytes = 2.0 * static_cast<double>(numel({s[0], s[1], s[2], s[3]}) * dtype_size(dt));
  } else {
    fail("bench: no graph for --op '", c.op, "' (internal error)");
  }
  g.mark_output(out, "out");
  return b;
}

Result run_case(Runtime& rt, const Case& c, DType dt, int reps) {
  std::vector<Built> builds;
  builds.push_back(build_case(rt, c, dt, false));
  if (c.op == "geglu") builds.push_back(build_case(rt, c, dt, true));
  ExecutorOptions eo;
  eo.timing = true;
  std::vector<std::unique_ptr<Executor>> exs;
  for (Built& b : builds) {
    exs.push_back(std::make_unique<Executor>(rt, *b.g, eo));
    for (auto& [n, v] : b.feed) exs.back()->set_input(n, v);
  }
  // the graphs in turn, rep by rep, so a change in the machine's speed meets each alike
  std::vector<std::vector<double>> times(exs.size());
  for (int i = 0; i < reps + 1; ++i)
    for (size_t e = 0; e < exs.size(); ++e) {
      auto t0 = std::chrono::steady_clock::now();
      exs[e]->run();
      auto t1 = std::chrono::steady_clock::now();
      double gpu = 0;
      for (auto& [label, ms] : exs[e]->timings()) gpu += ms;
      if (i) times[e].push_back(gpu > 0 ? gpu : std::chrono::duration<double, std::milli>(t1 - t0).count());
    }
  Result r;
  r.ms = util::median_of(times[0]);
  if (exs.size() > 1) r.unfused_ms = util::median_of(times[1]);
  r.gflop = exs[0]->flops() * 1e-9;
  r.bytes = builds[0].bytes;
  if (builds[0].gm) r.blas_ms = blas_gemm_ms(builds[0].gm, builds[0].gn, builds[0].gk, reps);
  return r;
}

// Each stage's last call: GPU time by op label, largest first.
void add_profile(nlohmann::json& j, const diffusion::Pipeline& pipe) {
  using Stage = diffusion::Progress::Stage;
  for (auto [stage, key] : {std::pair{Stage::encode, "vae_encode"}, {Stage::denoise, "unet"}, {Stage::decode, "vae_decode"}}) {
    std::map<std::string, std::pair<double, int>> by_label;
    double gpu = 0;
    for (auto& [label, ms] : pipe.timings(stage)) {
      by_label[label].first += ms, by_label[label].second += 1;
      gpu += ms;
    }
    if (by_label.empty()) continue;
    std::vector<std::pair<std::string, std::pair<double, int>>> rows(by_label.begin(), by_label.end());
    std::sort(rows.begin(), rows.end(), [](auto& a, auto& b) { return a.second.first > b.second.first; });
    nlohmann::json prof = nlohmann::json::array();
    for (auto& [label, v] : rows)
      prof.push_back({{"op", label}, {"ms", v.first}, {"dispatches", v.second}, {"share", v.first / gpu}});
    j[std::string(key) + "_profile"] = {{"gpu_ms", gpu}, {"ops", prof}};
  }
}

// The process's peak resident memory so far, in bytes (getrusage): host copies,
// staging and, on CPU devices such as lavapipe, the device memory itself.
uint64_t peak_host_bytes() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<uint64_t>(u.ru_maxrss) * 1024;  // Linux reports KiB
}

// The real pipeline on a model folder (random weights are fine): one JSON object.
// The device and driver a timing was taken on: timings compare only on one driver.
nlohmann::json device_json(Runtime& rt) {
  return {{"device", rt.context().info().name}, {"driver", rt.context().info().driver}};
}

void run_model_bench(const BenchOptions& o) {
  check(o.precision == "fp32" || o.precision == "fp16", "--precision must be fp16 or fp32");
  RuntimeOptions ro;
  ro.context.device = o.device;
  ro.max_device_memory = static_cast<uint64_t>(o.max_device_memory_gib * (1ull << 30));
  Runtime rt(ro);
  const DType dt = o.precision == "fp16" ? DType::f16 : DType::f32;
  auto t_setup = std::chrono::steady_clock::now();
  diffusion::Pipeline pipe(rt, o.model, dt, "", o.random_weights);
  auto [W, H] = parse_size(o.processing_res, pipe.manifest().processing_res, "--processing-res");
  HostTensor image({3, H, W});
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(-1, 1);
  for (float& v : image.data) v = u(rng);
  pipe.set_timing(o.profile);
  diffusion::RunOptions run;
  run.ensemble = o.ensemble;
  run.steps = o.steps;
  const int64_t f = pipe.vae_config().downscale();
  const double gflop = pipe.unet_flops(o.ensemble, H / f, W / f) * 1e-9;
  const double setup_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t_setup).count();
  if (o.unet_only) {
    // U-Net calls alone on random latents, the whole ensemble in one batch (no memory plan),
    // after one untimed warm-up call (first touch of the memory, lazy driver work)
    std::vector<double> steps = pipe.time_unet(o.ensemble, H / f, W / f, o.steps + 1);
    const double warmup = steps.front();
    steps.erase(steps.begin());
    const double step = util::median_of(steps);
    nlohmann::json j = device_json(rt);
    j.update({{"precision", o.precision}, {"processing_res", std::to_string(W) + "x" + std::to_string(H)},
              {"ensemble", o.ensemble}, {"steps", o.steps}, {"setup_ms", setup_ms}, {"warmup_ms", warmup},
              {"unet_step_ms", step}, {"unet_steps_ms", steps}, {"peak_device_bytes", rt.allocator().stats().peak},
              {"peak_host_bytes", peak_host_bytes()},
              {"unet_gflop", gflop}, {"unet_gflops_per_s", gflop / (step * 1e-3)}});
    if (o.profile) add_profile(j, pipe);
    std::printf("%s\n", o.json ? j.dump().c_str() : j.dump(2).c_str());
    return;
  }
  auto t0 = std::chrono::steady_clock::now();
  diffusion::RunResult r = pipe.run(image, run);
  auto t1 = std::chrono::steady_clock::now();
  calib::solve_4dof(r.incident);  // timed, result unused
  auto t2 = std::chrono::steady_clock::now();
  const double step = util::median_of(r.step_ms);
  nlohmann::json j = device_json(rt);
  j.update({{"precision", o.precision}, {"processing_res", std::to_string(W) + "x" + std::to_string(H)},
            {"ensemble", o.ensemble}, {"steps", o.steps}, {"setup_ms", setup_ms}, {"vae_encode_ms", r.encode_ms},
            {"unet_step_ms", step}, {"unet_steps_ms", r.step_ms}, {"vae_decode_ms", r.decode_ms},
            {"solve_ms", std::chrono::duration<double, std::milli>(t2 - t1).count()},
            {"total_ms", std::chrono::duration<double, std::milli>(t2 - t0).count()},
            {"peak_device_bytes", rt.allocator().stats().peak}, {"peak_host_bytes", peak_host_bytes()},
            {"reserved_device_bytes", rt.allocator().stats().reserved}, {"unet_gflop", gflop},
            {"unet_gflops_per_s", gflop / (step * 1e-3)},
            // how the run fitted the budget: members per U-Net call, decode tiles, Winograd
            {"plan", r.plan.describe(o.ensemble, H / f, W / f)}});
  if (o.profile) add_profile(j, pipe);
  std::printf("%s\n", o.json ? j.dump().c_str() : j.dump(2).c_str());
}

void run_bench(const BenchOptions& o) {
  if (!o.model.empty()) return run_model_bench(o);
  check(o.precision == "fp32" || o.precision == "fp16", "--precision must be fp16 or fp32");
  check(!o.op.empty() || o.shape.empty(), "--shape needs --op");
  std::vector<Case> cases;
  if (o.shape.empty()) {
    cases = default_cases(o.op);
  } else {
    // (parsed before the Case is built: GCC 12's ASan misreports unwinding out of an initializer list)
    std::vector<int64_t> shape = parse_shape(o.shape);
    cases.push_back({o.op, std::move(shape)});
  }
  check(!cases.empty(), "--op must be gemm, geglu, matmul, conv, attention or groupnorm, not '", o.op, "'");
  RuntimeOptions ro;
  ro.context.device = o.device;
  Runtime rt(ro);
  DType dt = o.precision == "fp16" ? DType::f16 : DType::f32;
  // every case's shape before any output; a case that cannot fit fails with its size
  // (the host holds fp32 copies of the inputs as well)
  for (const Case& c : cases) {
    const double bytes = case_elements(c) * static_cast<double>(dtype_size(dt));
    const double budget = static_cast<double>(rt.allocator().budget());
    check(bytes <= budget, "--op ", c.op, " --shape ", o.shape.empty() ? std::string("(default)") : o.shape, ": its tensors need ",
          static_cast<int64_t>(bytes / (1 << 20)), " MiB, more than the device's ", static_cast<int64_t>(budget / (1 << 20)),
          " MiB");
  }
  if (!o.json)
    std::printf("device: %s (%s), %s, median of %d\n%-10s %-26s %10s %10s %12s %12s\n",
                rt.context().info().name.c_str(), rt.context().info().driver.c_str(), o.precision.c_str(), o.reps, "op",
                "shape", "ms", "GFLOP/s", "sgemm ms", "sgemm GF/s");
  for (const Case& c : cases) {
    Result r = run_case(rt, c, dt, o.reps);
    std::string shape;
    for (size_t i = 0; i < c.shape.size(); ++i) {
      if (i) shape += ',';
      shape += std::to_string(c.shape[i]);
    }
    double rate = r.gflop > 0 ? r.gflop / (r.ms * 1e-3) : 0;
    double blas_rate = r.blas_ms > 0 ? r.gflop / (r.blas_ms * 1e-3) : 0;
    if (o.json) {
      nlohmann::json j = device_json(rt);
      j.update({{"precision", o.precision}, {"op", c.op}, {"shape", c.shape}, {"ms", r.ms}, {"gflop", r.gflop},
                {"gflops_per_s", rate}, {"gb_per_s", r.bytes > 0 ? r.bytes / (r.ms * 1e6) : 0.0},
                {"sgemm_ms", r.blas_ms}, {"sgemm_gflops_per_s", blas_rate}});
      if (c.op == "geglu") j["unfused_ms"] = r.unfused_ms;
      std::printf("%s\n", j.dump().c_str());
    } else {
      std::string bandwidth;
      if (r.bytes > 0) bandwidth = "  (" + std::to_string(r.bytes / (r.ms * 1e6)) + " GB/s)";
      if (c.op == "geglu") bandwidth = "  (unfused " + std::to_string(r.unfused_ms) + " ms)";
      std::printf("%-10s %-26s %10.2f %10.2f %12.2f %12.2f%s\n", c.op.c_str(), shape.c_str(), r.ms, rate, r.blas_ms,
                  blas_rate, bandwidth.c_str());
    }
    std::fflush(stdout);
  }
}

}  // namespace

void add_bench_command(CLI::App& app) {
  auto o = std::make_shared<BenchOptions>();
  CLI::App* cmd = app.add_subcommand("bench", "time kernels (GPU timestamps) beside OpenBLAS sgemm");
  cmd->add_option("--model", o->model, "time the whole pipeline on this model folder (random weights are fine)");
  cmd->add_option("--processing-res", o->processing_res, "with --model: N or WxH (default: the folder's)");
  cmd->add_option("--ensemble", o->ensemble, "with --model: members in the U-Net batch (1)")->check(integer_in(1, 1000));
  cmd->add_option("--steps", o->steps, "with --model: DDIM steps (2)")->check(integer_in(1, 1000));
  cmd->add_option("--max-device-memory", o->max_device_memory_gib, "GiB the allocator may reserve (default: the device heap; 3/4 of RAM on CPU devices)")
      ->check(finite_in(0, 1e6));
  cmd->add_option("--op", o->op, "gemm | geglu | matmul | conv | attention | groupnorm (default: all SD-2.1 768x768 shapes)");
  cmd->add_option("--shape", o->shape,
                  "gemm M,N,K | geglu M,N,K | matmul B,M,N,K | conv B,Ci,H,W,Co,k | attention B,Nq,Nk,heads,D | groupnorm B,C,H,W");
  cmd->add_option("--precision", o->precision, "fp32 | fp16");
  cmd->add_option("--device", o->device, "device index or name substring");
  cmd->add_option("--reps", o->reps, "timed repetitions (median reported)")->check(integer_in(1, 100000));
  cmd->add_flag("--json", o->json, "one JSON object per line");
  cmd->add_flag("--random-weights", o->random_weights,
                "with --model: read only the configs and use random weights (no checkpoint needed)");
  cmd->add_flag("--unet-only", o->unet_only, "with --model: time --steps U-Net calls on random latents, batch --ensemble, nothing else");
  cmd->add_flag("--profile", o->profile, "with --model: GPU time per op of the last encode, U-Net call and decode (timestamps)");
  cmd->callback([o] { run_bench(*o); });
}

}  // namespace diffcalib::app
