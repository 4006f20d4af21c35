#include "engine/diffusion/memory_plan.h"

#include <algorithm>
#include <cstdio>
#include <limits>
#include <vector>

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

std::vector<int64_t> tile_starts(int64_t size, int64_t tile, int64_t overlap) {
  std::vector<int64_t> s;
  for (int64_t p = 0; p + tile < size; p += tile - overlap) s.push_back(p);
  s.push_back(size - tile);
  return s;
}

StageMemory unet_memory(const models::UNetConfig& c, DType dt, int64_t batch, int64_t h, int64_t w, int64_t tokens,
                        const KernelOptions& kernels) {
  models::Weights weights(nullptr, dt, "unet");
  Graph g(dt);
  g.set_kernels(kernels);
  // as Pipeline::unet builds it: the held context's K and V stay alive all run
  Value context = g.input("context", {1, tokens, c.cross_attention_dim}, DType::f32);
  g.hold_input(context);
  g.mark_output(models::build_unet(g, weights, c, g.input("sample", {batch, c.in_channels, h, w}, DType::f32),
                                   g.input("t", {batch}), context),
                "out");
  return {graph_memory(g), weights.parameter_count()};
}

StageMemory encoder_memory(const models::VaeConfig& c, DType dt, int64_t H, int64_t W, const KernelOptions& kernels) {
  models::Weights weights(nullptr, dt, "vae");
  Graph g(dt);
  g.set_kernels(kernels);
  g.mark_output(models::build_vae_encoder(g, weights, c, g.input("image", {1, c.in_channels, H, W}, DType::f32)), "mean");
  return {graph_memory(g), weights.parameter_count()};
}

StageMemory decoder_memory(const models::VaeConfig& c, DType dt, int64_t h, int64_t w, const KernelOptions& kernels) {
  models::Weights weights(nullptr, dt, "vae");
  Graph g(dt);
  g.set_kernels(kernels);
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
  if (!winograd) s += ", direct convolutions (Winograd weights would not fit)";
  s += budget ? ", budget " + mib(budget) : ", no budget";
  return s;
}

namespace {

// A stage that does not fit the budget or the device's bindings: plan_run then tries
// the direct convolutions, whose weights are smaller.
class DoesNotFit : public Error {
 public:
  using Error::Error;
};

template <typename... Parts>
void check_fits(bool ok, Parts&&... parts) {
  if (!ok) throw DoesNotFit(message(std::forward<Parts>(parts)...));
}

// The plan with Winograd convolutions on or off in every stage's graph.
RunPlan plan_with(const models::UNetConfig& unet, const models::VaeConfig& vae, DType dt, const PlanRequest& r,
                  bool winograd) {
  const int64_t f = vae.downscale(), h = r.height / f, w = r.width / f;
  check(h > 0 && w > 0 && r.ensemble >= 1, "plan: bad processing size or ensemble");
  auto fits = [&](const GraphMemory& m) { return r.budget == 0 || with_headroom(m.total()) <= r.budget; };
  KernelOptions kernels = r.kernels;
  kernels.winograd = kernels.winograd && winograd;
  RunPlan p;
  p.budget = r.budget;
  p.winograd = winograd;

  p.encoder = encoder_memory(vae, dt, r.height, r.width, kernels).memory;
  check_fits(fits(p.encoder), "the VAE encoder at ", r.width, "x", r.height, " needs ", mib(with_headroom(p.encoder.total())),
             ", more than the device-memory budget of ", mib(r.budget), " (use a smaller processing size or a larger budget)");

  // the largest member batch that fits (binary search; memory grows with the batch)
  int64_t hi = r.max_batch > 0 ? std::min(r.max_batch, r.ensemble) : r.ensemble, lo = 1;
  p.unet = unet_memory(unet, dt, hi, h, w, r.context_tokens, kernels).memory;
  if (!fits(p.unet)) {
    GraphMemory one = unet_memory(unet, dt, 1, h, w, r.context_tokens, kernels).memory;
    check_fits(fits(one), "one U-Net call at latent ", w, "x", h, " needs ", mib(with_headroom(one.total())),
               ", more than the device-memory budget of ", mib(r.budget), " (use a smaller processing size, fp16, or a larger budget)");
    GraphMemory best = one;
    while (hi - lo > 1) {
      const int64_t mid = (lo + hi) / 2;
      GraphMemory m = unet_memory(unet, dt, mid, h, w, r.context_tokens, kernels).memory;
      if (fits(m)) lo = mid, best = m;
      else hi = mid;
    }
    hi = lo;
    p.unet = best;
  }
  p.unet_batch = hi;

  // the decoder: whole, else the tile that fits the budget, and whose activations each
  // fit one binding, in the fewest tiles, then with the least decoding to do (tiles x
  // their area): full-width or full-height strips where they fit (at 768x768 on
  // lavapipe, two strips of 55 x 96 latent pixels: 1.15x the whole decode, against
  // 2.25x for nine 48 x 48 squares), else squares. Fewest first: a tile's group norms
  // and attention see only the tile, so thin strips stray further from the whole
  // decode (the shipped VAE, 32 x 48 latent: mean difference 0.033 in strips of 4
  // rows, 0.020 of 8, 0.012 of 12), and by least work alone the shipped model at
  // 4096x4096 on lavapipe took 86 strips of 7 latent pixels instead of 6 of 107.
  const auto decoder_fits = [&](const GraphMemory& m) {
    return fits(m) && (r.max_activation_elements == 0 || m.largest_activation <= r.max_activation_elements);
  };
  p.tile_h = h, p.tile_w = w;
  p.decoder = decoder_memory(vae, dt, h, w, kernels).memory;
  if (!decoder_fits(p.decoder)) {
    struct Tile {
      int64_t th, tw, overlap, count, work;
    };
    std::vector<Tile> tiles;
    auto add = [&](int64_t th, int64_t tw) {
      if (th < 4 || tw < 4 || (th == h && tw == w)) return;
      const int64_t ov = std::max<int64_t>(1, std::min(th, tw) / 4);
      const int64_t count = static_cast<int64_t>(tile_starts(h, th, ov).size() * tile_starts(w, tw, ov).size());
      tiles.push_back({th, tw, ov, count, count * th * tw});
    };
    for (int64_t t = 4; t <= std::max(h, w); ++t) {
      if (t < h) add(t, w);
      if (t < w) add(h, t);
      if (t < h && t < w) add(t, t);
    }
    // fewest tiles first, then the least work; of equal work, the larger tile
    std::sort(tiles.begin(), tiles.end(), [](const Tile& a, const Tile& b) {
      if (a.count != b.count) return a.count < b.count;
      return a.work != b.work ? a.work < b.work : a.th * a.tw > b.th * b.tw;
    });
    bool found = false;
    int64_t smallest_failed = std::numeric_limits<int64_t>::max();  // a tile at least this large does not fit
    for (const Tile& t : tiles) {
      if (t.th * t.tw >= smallest_failed) continue;
      GraphMemory m = decoder_memory(vae, dt, t.th, t.tw, kernels).memory;
      if (!decoder_fits(m)) {
        smallest_failed = t.th * t.tw;
        continue;
      }
      p.tile_h = t.th, p.tile_w = t.tw, p.overlap = t.overlap, p.decoder = m, found = true;
      break;
    }
    check_fits(found || r.budget == 0, "the VAE decoder does not fit the device-memory budget of ", mib(r.budget),
               " even in 4x4 latent tiles (use a larger budget)");
    check_fits(found, "the VAE decoder's activations exceed the device's per-binding limit of ",
               r.max_activation_elements, " elements even in 4x4 latent tiles");
  }
  return p;
}

}  // namespace

RunPlan plan_run(const models::UNetConfig& unet, const models::VaeConfig& vae, DType dt, const PlanRequest& r) {
  // Winograd graphs where the budget takes them: their weights are larger, so a
  // budget they do not fit may still fit the direct convolutions (which then report
  // their own error if they do not)
  if (r.kernels.cpu && r.kernels.winograd && r.budget > 0) {
    try {
      return plan_with(unet, vae, dt, r, true);
    } catch (const DoesNotFit&) {
    }
    return plan_with(unet, vae, dt, r, false);
  }
  return plan_with(unet, vae, dt, r, true);
}

}  // namespace diffcalib::diffusion
