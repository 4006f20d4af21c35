#include "engine/diffusion/memory_plan.h"

#include <algorithm>
#include <cstdio>

#include "engine/error.h"
#include "engine/models/weights.h"

namespace diffcalib::diffusion {

namespace {

std::string mib(uint64_t bytes) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%.1f MiB", static_cast<double>(bytes) / (1 << 20));
  return buf;
}

}  // namespace

StageMemory unet_memory(const models::UNetConfig& c, DType dt, int64_t batch, int64_t h, int64_t w, int64_t tokens,
                        bool cpu) {
  models::Weights weights(nullptr, dt, "unet");
  Graph g(dt);
  g.set_cpu_kernels(cpu);
  g.mark_output(models::build_unet(g, weights, c, g.input("sample", {batch, c.in_channels, h, w}, DType::f32),
                                   g.input("t", {batch}), g.input("context", {1, tokens, c.cross_attention_dim}, DType::f32)),
                "out");
  return {graph_memory(g), weights.parameter_count()};
}

StageMemory encoder_memory(const models::VaeConfig& c, DType dt, int64_t H, int64_t W, bool cpu) {
  models::Weights weights(nullptr, dt, "vae");
  Graph g(dt);
  g.set_cpu_kernels(cpu);
  g.mark_output(models::build_vae_encoder(g, weights, c, g.input("image", {1, c.in_channels, H, W}, DType::f32)), "mean");
  return {graph_memory(g), weights.parameter_count()};
}

StageMemory decoder_memory(const models::VaeConfig& c, DType dt, int64_t h, int64_t w, bool cpu) {
  models::Weights weights(nullptr, dt, "vae");
  Graph g(dt);
  g.set_cpu_kernels(cpu);
  g.mark_output(models::build_vae_decoder(g, weights, c, g.input("latent", {1, c.latent_channels, h, w}, DType::f32)), "image");
  return {graph_memory(g), weights.parameter_count()};
}

uint64_t RunPlan::largest_stage() const { return std::max({unet.total(), encoder.total(), decoder.total()}); }

std::string RunPlan::describe(int64_t ensemble, int64_t h, int64_t w) const {
  std::string s = "U-Net " + std::to_string(unet_batch) + " of " + std::to_string(ensemble) + " members per call (" +
                  mib(unet.total()) + "), VAE encode " + mib(encoder.total()) + ", decode ";
  if (decode_tiled(h, w))
    s += "in " + std::to_string(tile_w) + "x" + std::to_string(tile_h) + " latent tiles overlapping by " +
         std::to_string(overlap) + " (" + mib(decoder.total()) + ")";
  else
    s += "whole (" + mib(decoder.total()) + ")";
  s += budget ? ", budget " + mib(budget) : ", no budget";
  return s;
}

RunPlan plan_run(const models::UNetConfig& unet, const models::VaeConfig& vae, DType dt, const PlanRequest& r) {
  const int64_t f = vae.downscale(), h = r.height / f, w = r.width / f;
  check(h > 0 && w > 0 && r.ensemble >= 1, "plan: bad processing size or ensemble");
  auto fits = [&](const GraphMemory& m) { return r.budget == 0 || with_headroom(m.total()) <= r.budget; };
  RunPlan p;
  p.budget = r.budget;

  p.encoder = encoder_memory(vae, dt, r.height, r.width, r.cpu_kernels).memory;
  check(fits(p.encoder), "the VAE encoder at ", r.width, "x", r.height, " needs ", mib(with_headroom(p.encoder.total())),
        ", more than the device-memory budget of ", mib(r.budget), " (use a smaller --processing-res or raise --max-device-memory)");

  // the largest member batch that fits (binary search; memory grows with the batch)
  int64_t hi = r.max_batch > 0 ? std::min(r.max_batch, r.ensemble) : r.ensemble, lo = 1;
  p.unet = unet_memory(unet, dt, hi, h, w, r.context_tokens, r.cpu_kernels).memory;
  if (!fits(p.unet)) {
    GraphMemory one = unet_memory(unet, dt, 1, h, w, r.context_tokens, r.cpu_kernels).memory;
    check(fits(one), "one U-Net call at latent ", w, "x", h, " needs ", mib(with_headroom(one.total())),
          ", more than the device-memory budget of ", mib(r.budget), " (use a smaller --processing-res, fp16, or raise --max-device-memory)");
    GraphMemory best = one;
    while (hi - lo > 1) {
      const int64_t mid = (lo + hi) / 2;
      GraphMemory m = unet_memory(unet, dt, mid, h, w, r.context_tokens, r.cpu_kernels).memory;
      if (fits(m)) lo = mid, best = m;
      else hi = mid;
    }
    hi = lo;
    p.unet = best;
  }
  p.unet_batch = hi;

  // the decoder: whole, else the largest square tile that fits
  p.tile_h = h, p.tile_w = w;
  p.decoder = decoder_memory(vae, dt, h, w, r.cpu_kernels).memory;
  if (!fits(p.decoder)) {
    bool found = false;
    for (int64_t t = std::max(h, w) / 2; t >= 4 && !found; t = t * 3 / 4) {
      const int64_t th = std::min(h, t), tw = std::min(w, t);
      GraphMemory m = decoder_memory(vae, dt, th, tw, r.cpu_kernels).memory;
      if (!fits(m)) continue;
      p.tile_h = th, p.tile_w = tw, p.decoder = m, found = true;
      p.overlap = std::max<int64_t>(1, std::min(th, tw) / 4);
    }
    check(found, "the VAE decoder does not fit the device-memory budget of ", mib(r.budget),
          " even in 4x4 latent tiles (raise --max-device-memory)");
  }
  return p;
}

}  // namespace diffcalib::diffusion
