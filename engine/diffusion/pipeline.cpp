#include "engine/diffusion/pipeline.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <random>

#include "engine/util/random.h"
#include "engine/error.h"
#include "engine/io/npy.h"
#include "engine/io/tensor_file.h"

namespace diffcalib::diffusion {

namespace fs = std::filesystem;

namespace {

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

bool all_finite(const std::vector<float>& v) {
  return std::all_of(v.begin(), v.end(), [](float x) { return std::isfinite(x); });
}

// Tells the caller where the run is; stops it when the caller says so.
void report(const RunOptions& o, Progress::Stage stage, int64_t done, int64_t total) {
  if (o.progress && !o.progress(Progress{stage, done, total})) throw Cancelled();
}

void check_finite(const std::vector<float>& v, const char* stage, DType precision) {
  for (float x : v)
    check(std::isfinite(x), "the network produced non-finite values in the ", stage,
          precision == DType::f16 ? " (try fp32 precision; the model or its weights may be broken)"
                                  : " (the model or its weights may be broken)");
}

}  // namespace

const char* stage_name(Progress::Stage s) {
  switch (s) {
    case Progress::Stage::encode: return "encode";
    case Progress::Stage::denoise: return "denoise";
    case Progress::Stage::decode: return "decode";
  }
  return "?";
}

HostTensor ensemble_depth(const std::vector<std::vector<float>>& members, int64_t H, int64_t W) {
  const size_t n = static_cast<size_t>(H * W), E = members.size();
  std::vector<double> mean(n, 0.0);
  for (const auto& m : members)
    for (size_t p = 0; p < n; ++p) mean[p] += m[p] / static_cast<double>(E);
  std::vector<std::vector<float>> aligned;
  for (const auto& m : members) {
    // least squares: s * m + t ~ mean
    double sx = 0, sy = 0, sxx = 0, sxy = 0;
    for (size_t p = 0; p < n; ++p) sx += m[p], sy += mean[p], sxx += double(m[p]) * m[p], sxy += m[p] * mean[p];
    const double det = n * sxx - sx * sx;
    const double s = det > 1e-12 ? (n * sxy - sx * sy) / det : 1.0, t = (sy - s * sx) / static_cast<double>(n);
    std::vector<float> a(n);
    for (size_t p = 0; p < n; ++p) a[p] = static_cast<float>(s * m[p] + t);
    aligned.push_back(std::move(a));
  }
  HostTensor out({H, W});
  std::vector<float> v(E);
  for (size_t p = 0; p < n; ++p) {
    for (size_t e = 0; e < E; ++e) v[e] = aligned[e][p];
    std::sort(v.begin(), v.end());
    out.data[p] = E % 2 ? v[E / 2] : 0.5f * (v[E / 2 - 1] + v[E / 2]);
  }
  auto [lo, hi] = std::minmax_element(out.data.begin(), out.data.end());
  const float lo_v = *lo, range = std::max(*hi - *lo, 1e-9f);
  for (float& x : out.data) x = (x - lo_v) / range;
  return out;
}

Manifest Manifest::load(const std::string& path) {
  Manifest m;
  if (!fs::exists(path)) return m;
  io::Config c = io::Config::load(path);
  if (c.has("unet_input_order")) m.unet_input_order = c.strings("unet_input_order");
  if (c.has("unet_output_order")) m.unet_output_order = c.strings("unet_output_order");
  m.depth_latent_init = c.string("depth_latent_init", "image_latent");
  m.processing_res = static_cast<int>(c.integer_in("processing_res", 8, 8192, 768));
  m.resize = c.string("resize", "squash");
  // trained_steps: written by tools/train, for the model card; variant, precision,
  // files and sources: by `diffcalib model import`, for `diffcalib model check`
  m.variant = c.string("variant", "");
  m.unknown_keys = c.unknown_keys({"unet_input_order", "unet_output_order", "depth_latent_init", "processing_res",
                                   "resize", "trained_steps", "variant", "precision", "files", "sources"});
  auto sorted = [](std::vector<std::string> v) {
    std::sort(v.begin(), v.end());
    return v;
  };
  check(sorted(m.unet_input_order) == std::vector<std::string>{"depth", "incident", "rgb"}, path,
        ": unet_input_order must list rgb, depth and incident once each");
  check(sorted(m.unet_output_order) == std::vector<std::string>{"depth", "incident"}, path,
        ": unet_output_order must list incident and depth once each");
  check(m.depth_latent_init == "image_latent" || m.depth_latent_init == "noise", path,
        ": depth_latent_init must be 'image_latent' or 'noise'");
  check(m.resize == "squash" || m.resize == "letterbox", path, ": resize must be 'squash' or 'letterbox'");
  return m;
}

HostTensor load_empty_text_embedding(const std::string& folder) {
  HostTensor t;
  const fs::path dir(folder);
  if (fs::exists(dir / "empty_text_embed.npy")) {
    t = io::read_npy((dir / "empty_text_embed.npy").string());
  } else {
    fs::path p = fs::exists(dir / "empty_text_embed.safetensors") ? dir / "empty_text_embed.safetensors"
                                                                  : dir / "empty_text_embed.pt";
    check(fs::exists(p), folder, ": no empty_text_embed.pt, .safetensors or .npy");
    auto file = io::open_tensor_file(p.string());
    check(file->tensors().size() == 1, p.string(), ": expected one tensor, found ", file->tensors().size());
    const auto& [key, st] = *file->tensors().begin();
    t = HostTensor(st.shape, io::to_float(st, key));
  }
  if (t.shape.size() == 2) t.shape.insert(t.shape.begin(), 1);
  check(t.shape.size() == 3 && t.shape[0] == 1, folder, ": the empty text embedding must be [1, T, D], not ",
        t.shape);
  return t;
}

namespace {

// What a Pipeline opens of a model folder, checked.
struct FolderParts {
  Manifest manifest;
  models::UNetConfig unet;
  models::VaeConfig vae;
  DdimScheduler scheduler;
  HostTensor empty_embed;
};

FolderParts open_folder(const std::string& folder, DType precision, const std::string& manifest_path,
                        bool random_weights, bool warn) {
  const fs::path dir(folder);
  check(fs::is_directory(dir), folder, ": model folder not found");
  FolderParts f;
  const std::string manifest_file = manifest_path.empty() ? (dir / "diffcalib.json").string() : manifest_path;
  f.manifest = Manifest::load(manifest_file);
  if (warn)
    for (const std::string& key : f.manifest.unknown_keys)
      std::fprintf(stderr, "diffcalib: warning: %s: unknown key '%s' (ignored)\n", manifest_file.c_str(), key.c_str());
  f.unet = models::UNetConfig::parse(io::Config::load((dir / "unet" / "config.json").string()));
  f.vae = models::VaeConfig::parse(io::Config::load((dir / "vae" / "config.json").string()));
  f.scheduler = DdimScheduler::from_config(io::Config::load((dir / "scheduler" / "scheduler_config.json").string()));
  const bool has_embed = fs::exists(dir / "empty_text_embed.npy") || fs::exists(dir / "empty_text_embed.pt") ||
                         fs::exists(dir / "empty_text_embed.safetensors");
  f.empty_embed = random_weights && !has_embed ? HostTensor({1, 2, f.unet.cross_attention_dim})
                                               : load_empty_text_embedding(folder);
  const int64_t L = f.vae.latent_channels;
  check(f.unet.in_channels == 3 * L && f.unet.out_channels == 2 * L, folder, ": the U-Net takes ",
        f.unet.in_channels, " and gives ", f.unet.out_channels, " channels; DiffCalib needs ", 3 * L, " and ", 2 * L);
  check(f.empty_embed.shape[2] == f.unet.cross_attention_dim, folder, ": the empty text embedding is ",
        f.empty_embed.shape, " but the U-Net's cross_attention_dim is ", f.unet.cross_attention_dim);
  if (random_weights) return f;
  // Check every tensor of both checkpoints against the configs now (shapes only).
  {
    models::Weights w(models::open_checkpoint((dir / "unet").string()), precision, "unet", true);
    Graph g(precision);
    models::build_unet(g, w, f.unet, g.input("s", {1, 3 * L, 8, 8}), g.input("t", {1}),
                       g.input("c", {1, f.empty_embed.shape[1], f.unet.cross_attention_dim}));
    w.check_all_used();
  }
  {
    models::Weights w(models::open_checkpoint((dir / "vae").string()), precision, "vae", true);
    Graph ge(precision), gd(precision);
    const int64_t down = f.vae.downscale();
    models::build_vae_encoder(ge, w, f.vae, ge.input("x", {1, f.vae.in_channels, down, down}));
    models::build_vae_decoder(gd, w, f.vae, gd.input("z", {1, L, 1, 1}));
    w.check_all_used();
  }
  return f;
}

}  // namespace

void check_model_folder(const std::string& folder, const std::string& manifest_path) {
  (void)open_folder(folder, DType::f32, manifest_path, false, false);
}

Pipeline::Pipeline(Runtime& rt, const std::string& folder, DType precision, const std::string& manifest_path,
                   bool random_weights)
    : rt_(rt), folder_(folder), precision_(precision), random_weights_(random_weights) {
  FolderParts f = open_folder(folder, precision, manifest_path, random_weights, true);
  manifest_ = std::move(f.manifest);
  unet_cfg_ = std::move(f.unet);
  vae_cfg_ = std::move(f.vae);
  scheduler_ = std::move(f.scheduler);
  empty_embed_ = std::move(f.empty_embed);
}

Pipeline::~Pipeline() = default;

void Pipeline::make_room(const StageKey& keep, uint64_t need) {
  const uint64_t budget = rt_.allocator().budget();
  if (budget == 0 || rt_.allocator().stats().in_use + with_headroom(need) <= budget) return;
  for (auto it = cache_.begin(); it != cache_.end();) it = it->first == keep ? std::next(it) : cache_.erase(it);
}

Executor& Pipeline::encoder(int64_t H, int64_t W, DType dt) {
  const StageKey key{Progress::Stage::encode, dt, 1, H, W};
  auto& b = cache_[key];
  if (!b.exec) {
    models::Weights w = weights("vae", dt);
    b.graph = std::make_unique<Graph>(dt);
    b.graph->set_kernels(graph_kernels());
    Value mean = models::build_vae_encoder(*b.graph, w, vae_cfg_, b.graph->input("image", {1, 3, H, W}, DType::f32));
    b.graph->mark_output(mean, "mean");
    make_room(key, graph_memory(*b.graph).total());
    b.exec = std::make_unique<Executor>(rt_, *b.graph, executor_options());
    b.graph->release_parameter_values();  // the weights live on the device now
  }
  return *b.exec;
}

Executor& Pipeline::decoder(int64_t h, int64_t w, DType dt) {
  const StageKey key{Progress::Stage::decode, dt, 1, h, w};
  auto& b = cache_[key];
  if (!b.exec) {
    models::Weights wt = weights("vae", dt);
    b.graph = std::make_unique<Graph>(dt);
    b.graph->set_kernels(graph_kernels());
    Value img = models::build_vae_decoder(*b.graph, wt, vae_cfg_,
                                          b.graph->input("latent", {1, vae_cfg_.latent_channels, h, w}, DType::f32));
    b.graph->mark_output(img, "image");
    make_room(key, graph_memory(*b.graph).total());
    b.exec = std::make_unique<Executor>(rt_, *b.graph, executor_options());
    b.graph->release_parameter_values();  // the weights live on the device now
  }
  return *b.exec;
}

Executor& Pipeline::unet(int64_t batch, int64_t h, int64_t w) {
  const StageKey key{Progress::Stage::denoise, precision_, batch, h, w};
  auto& b = cache_[key];
  if (!b.exec) {
    models::Weights wt = weights("unet", precision_);
    b.graph = std::make_unique<Graph>(precision_);
    Graph& g = *b.graph;
    g.set_kernels(graph_kernels());
    // the empty-text embedding, shared by every member: the cross attentions project
    // it once a call, not once a member, and as a held input only when it changes
    // (once per executor), not once a step
    Value context = g.input("context", {1, empty_embed_.shape[1], empty_embed_.shape[2]}, DType::f32);
    g.hold_input(context);
    Value y = models::build_unet(g, wt, unet_cfg_, g.input("sample", {batch, unet_cfg_.in_channels, h, w}, DType::f32),
                                 g.input("t", {batch}), context);
    g.mark_output(y, "out");
    make_room(key, graph_memory(g).total());
    b.exec = std::make_unique<Executor>(rt_, g, executor_options());
    g.release_parameter_values();
  }
  return *b.exec;
}

std::vector<double> Pipeline::time_unet(int64_t batch, int64_t h, int64_t w, int calls) {
  Executor& net = unet(batch, h, w);
  net.set_input("context", empty_embed_.data);
  std::vector<float> x(static_cast<size_t>(batch * unet_cfg_.in_channels * h * w));
  std::mt19937 rng(5);
  std::normal_distribution<float> normal;
  for (float& v : x) v = normal(rng);
  net.set_input("sample", x);
  net.set_input("t", std::vector<float>(static_cast<size_t>(batch), 501.0f));
  std::vector<double> ms;
  for (int i = 0; i < calls; ++i) {
    const auto start = std::chrono::steady_clock::now();
    net.run();
    ms.push_back(ms_since(start));
  }
  return ms;
}

models::Weights Pipeline::weights(const std::string& part, DType dt) const {
  if (random_weights_) return models::Weights::random(dt, part);
  return models::Weights(models::open_checkpoint(folder_ + "/" + part), dt, part);
}

KernelOptions Pipeline::graph_kernels() const {
  KernelOptions k = rt_.context().kernels();
  k.winograd = k.winograd && winograd_;
  return k;
}

ExecutorOptions Pipeline::executor_options() const {
  ExecutorOptions eo;
  eo.timing = timing_;
  return eo;
}

std::vector<std::pair<std::string, double>> Pipeline::timings(Progress::Stage stage) const {
  const Executor* last = nullptr;  // keys sort by batch: the largest batch built
  for (const auto& [key, b] : cache_)
    if (key.stage == stage && key.dtype == precision_ && b.exec) last = b.exec.get();
  return last ? last->timings() : std::vector<std::pair<std::string, double>>{};
}

RunPlan Pipeline::plan(int64_t H, int64_t W, int64_t ensemble, int64_t max_batch) const {
  const auto key = std::make_tuple(H, W, ensemble, max_batch);
  if (auto it = plans_.find(key); it != plans_.end()) return it->second;
  PlanRequest r;
  r.height = H, r.width = W, r.ensemble = ensemble, r.max_batch = max_batch;
  r.context_tokens = empty_embed_.shape[1];
  r.budget = rt_.allocator().budget();
  r.kernels = rt_.context().kernels();
  const vk::DeviceLimits& lim = rt_.context().limits();
  r.max_activation_elements = activation_limit(lim.max_texel_buffer_elements, lim.min_texel_offset_alignment);
  return plans_[key] = plan_run(unet_cfg_, vae_cfg_, precision_, r);
}

void Pipeline::use_winograd(bool on) {
  if (on == winograd_) return;
  cache_.clear();  // built the other way
  winograd_ = on;
}

void Pipeline::note_fp16_overflow(const char* stage) {
  if (!vae_fp32_)
    std::fprintf(stderr, "diffcalib: the fp16 %s overflowed (non-finite values); running the VAE in fp32 from here on\n", stage);
  vae_fp32_ = true;
}

std::vector<float> Pipeline::decode_window(const std::vector<float>& z, int64_t h, int64_t w, bool* fell_back) {
  for (;;) {
    const DType dt = vae_fp32_ ? DType::f32 : precision_;
    Executor& dec = decoder(h, w, dt);
    dec.set_input("latent", z);
    dec.run();
    std::vector<float> img = dec.read("image").data;
    if (all_finite(img)) return img;
    check_finite(dt == DType::f16 ? std::vector<float>{} : img, "VAE decoder", dt);
    note_fp16_overflow("VAE decoder");
    if (fell_back) *fell_back = true;
  }
}

std::vector<float> Pipeline::decode(const std::vector<float>& z, int64_t h, int64_t w, const RunPlan& plan, bool* fell_back) {
  const int64_t L = vae_cfg_.latent_channels, f = vae_cfg_.downscale(), C = vae_cfg_.out_channels;
  check(static_cast<int64_t>(z.size()) == L * h * w, "decode: the latent is not [", L, ", ", h, ", ", w, "]");
  use_winograd(plan.winograd);
  if (!plan.decode_tiled(h, w)) return decode_window(z, h, w, fell_back);
  // Overlapping tiles, each weighted by a ramp across the part it shares with a
  // neighbour, normalised by the summed weights.
  const int64_t th = plan.tile_h, tw = plan.tile_w, ov = plan.overlap, H = h * f, W = w * f;
  std::vector<double> sum(static_cast<size_t>(C * H * W), 0.0), weight(static_cast<size_t>(H * W), 0.0);
  std::vector<float> tile(static_cast<size_t>(L * th * tw));
  auto ramp = [&](int64_t local, int64_t extent, bool before, bool after) {
    const double r = static_cast<double>(ov * f);
    double v = 1.0;
    if (before) v = std::min(v, (local + 0.5) / r);
    if (after) v = std::min(v, (extent - local - 0.5) / r);
    return v;
  };
  for (int64_t y0 : tile_starts(h, th, ov))
    for (int64_t x0 : tile_starts(w, tw, ov)) {
      for (int64_t c = 0; c < L; ++c)
        for (int64_t y = 0; y < th; ++y)
          std::copy_n(z.begin() + (c * h + y0 + y) * w + x0, tw, tile.begin() + (c * th + y) * tw);
      const std::vector<float> img = decode_window(tile, th, tw, fell_back);
      const int64_t TH = th * f, TW = tw * f;
      for (int64_t y = 0; y < TH; ++y) {
        const double wy = ramp(y, TH, y0 > 0, y0 + th < h);
        for (int64_t x = 0; x < TW; ++x) {
          const double wgt = wy * ramp(x, TW, x0 > 0, x0 + tw < w);
          const int64_t p = (y0 * f + y) * W + x0 * f + x;
          weight[static_cast<size_t>(p)] += wgt;
          for (int64_t c = 0; c < C; ++c)
            sum[static_cast<size_t>(c * H * W + p)] += wgt * img[static_cast<size_t>((c * TH + y) * TW + x)];
        }
      }
    }
  std::vector<float> out(sum.size());
  for (int64_t c = 0; c < C; ++c)
    for (int64_t p = 0; p < H * W; ++p)
      out[static_cast<size_t>(c * H * W + p)] = static_cast<float>(sum[static_cast<size_t>(c * H * W + p)] / weight[static_cast<size_t>(p)]);
  return out;
}

Pipeline::Framed Pipeline::frame(const HostTensor& rgb, int64_t W, int64_t H) const {
  const int64_t f = vae_cfg_.downscale();
  check_parameter(W % f == 0 && H % f == 0, "processing_size", W, "x", H, " must be a multiple of ", f);
  check(rgb.shape.size() == 3 && rgb.shape[0] == 3, "frame: image must be [3, H, W], not ", rgb.shape);
  Framed out;
  out.region = fit_region(rgb.shape[2], rgb.shape[1], W, H, manifest_.letterbox());
  out.canvas = frame_image(rgb, W, H, out.region);
  return out;
}

RunResult Pipeline::run(const HostTensor& image, const RunOptions& o) {
  check(image.shape.size() == 3 && image.shape[0] == 3, "pipeline: image must be [3, H, W], not ", image.shape);
  const int64_t H = image.shape[1], W = image.shape[2], f = vae_cfg_.downscale();
  check_parameter(H % f == 0 && W % f == 0, "processing_size", W, "x", H, " must be a multiple of ", f);
  check_parameter(o.ensemble >= 1 && o.ensemble <= 1000, "ensemble", "must be between 1 and 1000, not ", o.ensemble);
  const int64_t E = o.ensemble, L = vae_cfg_.latent_channels, h = H / f, w = W / f, plane = L * h * w;
  const float scale = vae_cfg_.scaling_factor;
  const std::vector<int> timesteps = scheduler_.timesteps(o.steps);
  RunResult r;

  // 1-2. encode; the latent is the mean of the distribution, scaled
  r.plan = plan(H, W, E, o.max_batch);
  use_winograd(r.plan.winograd);
  auto t0 = std::chrono::steady_clock::now();
  std::vector<float> rgb;
  for (;;) {
    const DType dt = vae_fp32_ ? DType::f32 : precision_;
    Executor& enc = encoder(H, W, dt);
    enc.set_input("image", image.data);
    enc.run();
    rgb = enc.read("mean").data;
    if (all_finite(rgb)) break;
    check_finite(dt == DType::f16 ? std::vector<float>{} : rgb, "VAE encoder", dt);
    note_fp16_overflow("VAE encoder");
    r.vae_fp32_fallback = true;
  }
  for (float& v : rgb) v *= scale;
  r.encode_ms = ms_since(t0);
  report(o, Progress::Stage::encode, 1, 1);

  // initial latents: incident from noise; depth from noise or a copy of the image latent
  const int nc = manifest_.noise_channels();
  HostTensor noise;
  if (o.noise) {
    noise = *o.noise;
    check_parameter(noise.shape == Shape{E, nc, h, w}, "noise", "must be float32 ", to_string(Shape{E, nc, h, w}),
          " (ensemble, ", nc, " channels, latent height, width), not ", noise.shape);
    for (float v : noise.data) check_parameter(std::isfinite(v), "noise", "holds a value that is not finite (", v, ")");
  } else {
    noise = HostTensor({E, nc, h, w});
    util::NormalGenerator gen(o.seed);
    noise.data = gen.take(static_cast<size_t>(noise.numel()));
  }
  std::vector<float> incident(static_cast<size_t>(E * plane)), depth(static_cast<size_t>(E * plane));
  for (int64_t e = 0; e < E; ++e) {
    const float* n = noise.data.data() + e * nc * h * w;  // incident's 4 channels, then depth's
    std::copy(n, n + plane, incident.begin() + e * plane);
    if (manifest_.depth_from_noise()) std::copy(n + plane, n + 2 * plane, depth.begin() + e * plane);
    else std::copy(rgb.begin(), rgb.end(), depth.begin() + e * plane);
  }

  // 3-4. denoise, in chunks of members when asked (the same result either way)
  t0 = std::chrono::steady_clock::now();
  const int64_t batch = r.plan.unet_batch;
  int64_t member_steps = 0;
  for (int64_t e0 = 0; e0 < E; e0 += batch) {
    const int64_t nb = std::min(batch, E - e0);
    Executor& net = unet(nb, h, w);
    net.set_input("context", empty_embed_.data);
    std::vector<float> x(static_cast<size_t>(nb * 3 * plane));
    for (int t : timesteps) {
      for (int64_t i = 0; i < nb; ++i) {
        float* dst = x.data() + i * 3 * plane;
        for (const std::string& part : manifest_.unet_input_order) {
          const float* src = part == "rgb" ? rgb.data()
                             : part == "depth" ? depth.data() + (e0 + i) * plane
                                               : incident.data() + (e0 + i) * plane;
          std::copy(src, src + plane, dst);
          dst += plane;
        }
      }
      net.set_input("sample", x);
      net.set_input("t", std::vector<float>(static_cast<size_t>(nb), static_cast<float>(t)));
      const auto step_start = std::chrono::steady_clock::now();
      net.run();
      r.step_ms.push_back(ms_since(step_start));
      HostTensor pred = net.read("out");
      check_finite(pred.data, "U-Net", precision_);
      for (int64_t i = 0; i < nb; ++i) {
        const float* p = pred.data.data() + i * 2 * plane;
        for (int k = 0; k < 2; ++k) {
          std::vector<float>& lat = manifest_.unet_output_order[static_cast<size_t>(k)] == "incident" ? incident : depth;
          scheduler_.step({p + k * plane, static_cast<size_t>(plane)}, t, o.steps,
                          {lat.data() + (e0 + i) * plane, static_cast<size_t>(plane)});
        }
      }
      member_steps += nb;
      report(o, Progress::Stage::denoise, member_steps, E * static_cast<int64_t>(timesteps.size()));
    }
  }
  r.denoise_ms = ms_since(t0);

  // 5-6. decode each member, clip, average
  t0 = std::chrono::steady_clock::now();
  const int64_t pix = H * W;
  r.incident = HostTensor({H, W, 3});
  r.depth = HostTensor({H, W});
  std::vector<double> inc_sum(static_cast<size_t>(3 * pix), 0.0), dep_sum(static_cast<size_t>(3 * pix), 0.0);
  std::vector<std::vector<float>> member_depth;
  for (int64_t e = 0; e < E; ++e) {
    for (int which = 0; which < 2; ++which) {
      const std::vector<float>& lat = which == 0 ? incident : depth;
      std::vector<float> z(lat.begin() + e * plane, lat.begin() + (e + 1) * plane);  // member e only
      for (float& v : z) v /= scale;
      HostTensor img({3, H, W}, decode(z, h, w, r.plan, &r.vae_fp32_fallback));
      for (float& v : img.data) v = std::clamp(v, -1.0f, 1.0f);
      auto& sum = which == 0 ? inc_sum : dep_sum;
      for (size_t i = 0; i < img.data.size(); ++i) sum[i] += img.data[i];
      if (which == 1) {
        std::vector<float> d(static_cast<size_t>(pix));
        for (int64_t p = 0; p < pix; ++p)
          d[static_cast<size_t>(p)] = ((img.data[static_cast<size_t>(p)] + img.data[static_cast<size_t>(pix + p)] +
                                        img.data[static_cast<size_t>(2 * pix + p)]) / 3.0f + 1.0f) / 2.0f;
        member_depth.push_back(std::move(d));
      }
      if (which == 0) {
        HostTensor m({H, W, 3});
        for (int64_t c = 0; c < 3; ++c)
          for (int64_t p = 0; p < pix; ++p) m.data[static_cast<size_t>(p * 3 + c)] = img.data[static_cast<size_t>(c * pix + p)];
        r.member_incident.push_back(std::move(m));
      }
    }
    report(o, Progress::Stage::decode, e + 1, E);
  }
  for (int64_t p = 0; p < pix; ++p) {
    double d = 0;
    for (int64_t c = 0; c < 3; ++c) {
      r.incident.data[static_cast<size_t>(p * 3 + c)] = static_cast<float>(inc_sum[static_cast<size_t>(c * pix + p)] / E);
      d += static_cast<float>(dep_sum[static_cast<size_t>(c * pix + p)] / E);
    }
    r.depth.data[static_cast<size_t>(p)] = static_cast<float>(d / 3);
  }
  if (o.region && !o.region->covers(W, H)) {
    const Region& g = *o.region;
    r.incident = crop_hwc(r.incident, g);
    r.depth = crop_hwc(r.depth, g);
    for (HostTensor& m : r.member_incident) m = crop_hwc(m, g);
    for (std::vector<float>& d : member_depth) d = crop_hwc(HostTensor({H, W}, std::move(d)), g).data;
    r.depth_aligned = ensemble_depth(member_depth, g.height, g.width);
  } else {
    r.depth_aligned = ensemble_depth(member_depth, H, W);
  }
  r.decode_ms = ms_since(t0);
  return r;
}

}  // namespace diffcalib::diffusion
