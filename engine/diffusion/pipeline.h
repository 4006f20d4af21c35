// The DiffCalib inference loop (docs/reference.md "Inference"): VAE-encode the image,
// denoise the incident (and depth) latents of every ensemble member with DDIM,
// decode each member, average. Image in, incident map and depth out; the solver
// lives in calib/.
#pragma once
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "engine/diffusion/ddim.h"
#include "engine/diffusion/framing.h"
#include "engine/diffusion/memory_plan.h"
#include "engine/graph/executor.h"
#include "engine/models/unet.h"
#include "engine/models/vae.h"
#include "engine/runtime.h"

namespace diffcalib::diffusion {

// diffcalib.json: how the U-Net's inputs and outputs are laid out.
struct Manifest {
  std::vector<std::string> unet_input_order{"rgb", "depth", "incident"};
  std::string depth_latent_init = "image_latent";  // or "noise"
  std::vector<std::string> unet_output_order{"incident", "depth"};
  int processing_res = 768;
  std::string resize = "squash";  // or "letterbox" (framing.h); the reference squashes
  std::string variant;  // "best" or "pcd" where `diffcalib model import` wrote the folder
  // Keys the file holds that nothing reads (a typo such as processing_resolution):
  // the pipeline warns of them once on stderr.
  std::vector<std::string> unknown_keys;
  static Manifest load(const std::string& path);  // defaults when the file does not exist
  bool depth_from_noise() const { return depth_latent_init == "noise"; }
  bool letterbox() const { return resize == "letterbox"; }
  // Channels of --noise per member: 4 per latent that starts from noise.
  int noise_channels() const { return depth_from_noise() ? 8 : 4; }
};

// Checks a model folder as Pipeline opens it, without a device: the manifest, the
// configs, the empty text embedding and the shape of every checkpoint tensor.
// Throws diffcalib::Error naming the file and key of the first problem.
void check_model_folder(const std::string& folder, const std::string& manifest_path = "");

// Where a run is: after the encode (1 of 1), after every U-Net call (members x
// steps done of ensemble x steps) and after each member's decode (members done).
struct Progress {
  enum class Stage { encode, denoise, decode };
  Stage stage = Stage::encode;
  int64_t done = 0, total = 0;
};
// Returns false to stop the run: Pipeline::run then throws Cancelled.
using ProgressFn = std::function<bool(const Progress&)>;
const char* stage_name(Progress::Stage s);

struct RunOptions {
  int steps = 10;
  int ensemble = 10;
  uint64_t seed = 42;
  std::optional<HostTensor> noise;  // [E, noise_channels, h, w], replaces the generator
  int max_batch = 0;                // members per U-Net batch; 0: as many as fit the memory budget
  // The image's region of the canvas (a letterbox): every map of the result is
  // cropped to it, and the aligned depth is computed inside it. Unset: the whole canvas.
  std::optional<Region> region;
  ProgressFn progress;  // optional; called from the thread that runs
};

struct RunResult {
  HostTensor incident;                   // [H, W, 3], mean of the members' clipped maps
  HostTensor depth;                      // [H, W], members' clipped depth averaged, then over channels
  std::vector<HostTensor> member_incident;  // [H, W, 3] per member
  // The point-cloud depth of the reference's pcd variant, in [0, 1]: each member's
  // depth (channel mean of the clipped decode, mapped to [0, 1]) aligned to the
  // members' mean by least-squares scale and shift, the per-pixel median, then
  // min-max normalised. (Marigold aligns the members jointly; aligning each to
  // their mean is the closed-form version of the same idea.)
  HostTensor depth_aligned;
  RunPlan plan;                  // how the run fitted the device-memory budget
  bool vae_fp32_fallback = false;  // the fp16 VAE overflowed and a stage was redone in fp32
  double encode_ms = 0, denoise_ms = 0, decode_ms = 0;
  std::vector<double> step_ms;  // wall time of each U-Net call (whole batch), in order
};

class Pipeline {
 public:
  // folder: unet/ vae/ scheduler/ empty_text_embed.* diffcalib.json (docs/cli-and-model.md).
  // manifest_path overrides folder/diffcalib.json.
  // random_weights: only the configs are read; every parameter gets random values
  // (models::Weights::random), and the empty text embedding is zeros [1, 2, D] (the official shape)
  // when the folder has none (benchmarks without a checkpoint).
  Pipeline(Runtime& rt, const std::string& folder, DType precision, const std::string& manifest_path = "",
           bool random_weights = false);
  ~Pipeline();
  // image: [3, H, W] in [-1, 1] at the processing size (a multiple of the VAE factor),
  // as frame_image makes it.
  RunResult run(const HostTensor& image, const RunOptions& o);
  // An image ([3, h, w] in [0, 1]) framed on a W x H canvas as the manifest's
  // `resize` says: the network input and the image's region of it (framing.h).
  struct Framed {
    HostTensor canvas;
    Region region;
  };
  Framed frame(const HostTensor& rgb, int64_t W, int64_t H) const;
  const Manifest& manifest() const { return manifest_; }
  Runtime& runtime() const { return rt_; }  // the device it runs on
  const models::UNetConfig& unet_config() const { return unet_cfg_; }
  const models::VaeConfig& vae_config() const { return vae_cfg_; }
  const DdimScheduler& scheduler() const { return scheduler_; }
  // Floating-point operations of one U-Net call at this batch and latent size (builds it if needed).
  double unet_flops(int64_t batch, int64_t h, int64_t w) { return unet(batch, h, w).flops(); }
  // GPU timestamps around every dispatch of the stages built from now on; timings
  // gives (op label, ms) of the last call of a stage at the pipeline's precision
  // (the U-Net: of the largest batch built).
  void set_timing(bool on) { timing_ = on; }
  // Wall milliseconds of `calls` U-Net calls on random latents (benchmarks).
  std::vector<double> time_unet(int64_t batch, int64_t h, int64_t w, int calls);
  std::vector<std::pair<std::string, double>> timings(Progress::Stage stage) const;
  // How a run at this processing size fits the device's memory budget.
  RunPlan plan(int64_t H, int64_t W, int64_t ensemble, int64_t max_batch = 0) const;
  // One latent [L, h, w] (already divided by the scaling factor) to an image [3, h*f, w*f], per plan.
  std::vector<float> decode(const std::vector<float>& latent, int64_t h, int64_t w, const RunPlan& plan,
                            bool* fell_back = nullptr);

 private:
  // The VAE stages run in fp32 once the fp16 VAE has overflowed (vae_fp32_).
  Executor& encoder(int64_t H, int64_t W, DType dt);
  Executor& decoder(int64_t h, int64_t w, DType dt);
  Executor& unet(int64_t batch, int64_t h, int64_t w);
  // Frees the other stages' executors when `need` more bytes would pass the budget.
  // What an executor of cache_ was built for.
  struct StageKey {
    Progress::Stage stage;
    DType dtype;
    int64_t batch, h, w;
    auto operator<=>(const StageKey&) const = default;
  };
  void make_room(const StageKey& keep, uint64_t need);
  std::vector<float> decode_window(const std::vector<float>& latent, int64_t h, int64_t w, bool* fell_back);
  void note_fp16_overflow(const char* stage);
  void use_winograd(bool on);  // as a plan says; clears cache_ when that changes
  models::Weights weights(const std::string& part, DType dt) const;
  ExecutorOptions executor_options() const;
  KernelOptions graph_kernels() const;  // the device's, with the plan's Winograd choice

  Runtime& rt_;
  std::string folder_;
  DType precision_;
  Manifest manifest_;
  models::UNetConfig unet_cfg_;
  models::VaeConfig vae_cfg_;
  DdimScheduler scheduler_;
  HostTensor empty_embed_;  // [1, T, D]
  std::unique_ptr<io::TensorFile> unet_file_, vae_file_;
  struct Built {
    std::unique_ptr<Graph> graph;
    std::unique_ptr<Executor> exec;
  };
  std::map<StageKey, Built> cache_;
  bool vae_fp32_ = false;
  bool winograd_ = true;  // the graphs in cache_ take Winograd convolutions (RunPlan::winograd)
  bool timing_ = false;
  bool random_weights_ = false;
  // plans by (H, W, ensemble, max_batch): sizing builds shape-only graphs, once per size
  mutable std::map<std::tuple<int64_t, int64_t, int64_t, int64_t>, RunPlan> plans_;
};

// Members' depth maps ([0, 1], H*W each) aligned and reduced as RunResult::depth_aligned.
HostTensor ensemble_depth(const std::vector<std::vector<float>>& members, int64_t H, int64_t W);

// Loads the empty-prompt embedding from empty_text_embed.pt / .safetensors / .npy.
HostTensor load_empty_text_embedding(const std::string& folder);

}  // namespace diffcalib::diffusion
