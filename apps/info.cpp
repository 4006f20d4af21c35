// `diffcalib info [DIR]`: the Vulkan devices and what the engine will use of
// them; with a model folder, its architecture, parameter counts, and the device
// memory a run needs at a processing size and ensemble batch.
#include <cstdio>
#include <filesystem>
#include <optional>

#include "apps/commands.h"
#include "apps/device_check.h"
#include "apps/options.h"
#include "engine/diffusion/memory_plan.h"
#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/graph/planner.h"
#include "engine/io/config.h"
#include "engine/models/unet.h"
#include "engine/models/vae.h"
#include "engine/runtime.h"

namespace diffcalib::app {

namespace {

const char* type_name(VkPhysicalDeviceType t) {
  switch (t) {
    case VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: return "discrete GPU";
    case VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: return "integrated GPU";
    case VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: return "virtual GPU";
    case VK_PHYSICAL_DEVICE_TYPE_CPU: return "CPU";
    default: return "other";
  }
}

struct InfoOptions {
  std::string dir;
  std::string device;
  std::string processing_res;
  int batch = 10;
  std::string precision = "fp16";
  double max_device_memory_gib = 0;
  std::string kernels;  // "gpu" (the default without --device) or "cpu"
  bool check = false;
};

std::string mib(uint64_t b) { return std::to_string((b + (1 << 19)) >> 20) + " MiB"; }

std::string with_commas(uint64_t v) {
  const std::string digits = std::to_string(v);
  std::string out;
  for (size_t i = 0; i < digits.size(); ++i) {
    if (i && (digits.size() - i) % 3 == 0) out += ',';
    out += digits[i];
  }
  return out;
}

void print_devices(const InfoOptions& o) {
  std::printf("Vulkan devices:\n");
  for (const auto& d : vk::Context::list_devices())
    std::printf("  %u: %s (%s, %.1f GiB device-local%s%s)\n", d.index, d.name.c_str(), type_name(d.type),
                static_cast<double>(d.device_local_bytes) / (1 << 30), d.driver.empty() ? "" : "; driver ",
                d.driver.c_str());
  vk::ContextOptions co;
  co.device = o.device;
  co.cache_dir = "-";
  vk::Context ctx(co);
  const auto& l = ctx.limits();
  std::printf("selected: %u: %s\n", ctx.info().index, ctx.info().name.c_str());
  std::printf("  per-binding elements %llu, storage-buffer range %llu MiB, largest allocation %llu MiB\n",
              static_cast<unsigned long long>(l.max_texel_buffer_elements),
              static_cast<unsigned long long>(l.max_storage_buffer_range >> 20),
              static_cast<unsigned long long>(l.max_allocation_size >> 20));
  std::printf("  shared memory %u KiB, subgroup %u, fp16 arithmetic %s, fp16 texel read/write %s/%s, timestamps %s\n",
              l.max_shared_memory >> 10, l.subgroup_size, l.float16_arithmetic ? "yes" : "no",
              l.r16f_texel_read ? "yes" : "no", l.r16f_texel_write ? "yes" : "no", l.timestamps ? "yes" : "no");
  const KernelOptions& k = ctx.kernels();
  const vk::MatrixShape* unit = ctx.matrix_shape();
  const std::string coopmat_line =
      unit ? "cooperative-matrix variants (matrix units, " + vk::describe(*unit) + ")" : std::string();
  std::printf("  kernels: %s%s%s%s%s\n", k.cpu       ? "CPU-device variants (register blocks, no shared memory)"
                                       : k.coopmat ? coopmat_line.c_str()
                                                   : "GPU variants (shared-memory tiles)",
              k.cpu && k.row_loops ? ", output rows in loops" : "",
              k.cpu && !k.winograd ? ", no Winograd (DIFFCALIB_WINOGRAD=0)" : "",
              k.cpu && k.winograd && !k.winograd2 ? ", no F(2x2) Winograd (DIFFCALIB_WINOGRAD2=0)" : "",
              k.cpu && !k.attention_rows ? ", attention through GEMMs (DIFFCALIB_ATTENTION_ROWS=0)" : "");
  // every shape the device offers; the cooperative-matrix kernels take one (kernel_matrix_shape)
  const auto& shapes = ctx.info().matrix_shapes;
  std::printf("  matrix units (%s): %s\n", vk::kCooperativeMatrixExtension, shapes.empty() ? "none" : "");
  for (const auto& s : shapes) std::printf("    %s\n", vk::describe(s).c_str());
  std::printf("  outputs: %s\n", !ctx.storage_outputs() ? "storage texel buffers (DIFFCALIB_STORAGE_OUTPUTS=0)"
                                  : l.storage16 ? "storage buffers up to the range above, fp32 and fp16"
                                                : "storage buffers up to the range above for fp32, texel buffers for fp16");
  if (!o.check) return;
  RuntimeOptions ro;
  ro.context = co;
  Runtime rt(ro);
  std::printf("check: each kernel family on %s (%s kernels), against the CPU reference\n", rt.context().info().name.c_str(),
              kernel_family(rt.context().kernels()));
  std::fflush(stdout);
  if (const int failed = check_device(rt))
    fail(failed, " kernel check(s) differ from the CPU reference on ", rt.context().info().name, " (",
         rt.context().info().driver, ")");
}

void print_model(const InfoOptions& o) {
  namespace fs = std::filesystem;
  const fs::path dir(o.dir);
  check(fs::is_directory(dir), o.dir, ": not a directory");
  check(o.precision == "fp16" || o.precision == "fp32", "--precision must be fp16 or fp32");
  check(o.kernels.empty() || o.kernels == "gpu" || o.kernels == "cpu" || o.kernels == "coopmat",
        "--kernels must be gpu, cpu or coopmat, not '", o.kernels, "'");
  // With --device, the plan is that device's: its kernels and its per-binding limit,
  // which decides where the decode must be tiled. Without, no device is opened.
  std::optional<vk::Context> device;
  if (!o.device.empty()) {
    check(o.kernels.empty(), "--kernels and --device: the device decides the kernels; give one of them");
    vk::ContextOptions co;
    co.device = o.device;
    device.emplace(co);
  }
  const KernelOptions kernels = device ? device->kernels() : kernel_options({}, o.kernels.empty() ? "gpu" : o.kernels);
  const bool cpu = kernels.cpu;
  const DType dt = o.precision == "fp16" ? DType::f16 : DType::f32;
  auto ucfg = models::UNetConfig::parse(io::Config::load((dir / "unet" / "config.json").string()));
  auto vcfg = models::VaeConfig::parse(io::Config::load((dir / "vae" / "config.json").string()));
  const diffusion::Manifest manifest = diffusion::Manifest::load((dir / "diffcalib.json").string());
  const int64_t default_res = manifest.processing_res;
  auto [W, H] = parse_size(o.processing_res, default_res, "--processing-res");
  const int64_t f = vcfg.downscale();
  check(W % f == 0 && H % f == 0, "processing size ", W, "x", H, " must be a multiple of the VAE's factor ", f);

  auto checkpoint = [&](const char* sub) -> std::string {
    for (const char* name : {"diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin"})
      if (fs::exists(dir / sub / name)) {
        auto file = io::open_tensor_file((dir / sub / name).string());
        std::string t = file->tensors().empty() ? "?" : io::stored_type_name(file->tensors().begin()->second.type);
        return std::string(name) + " (" + t + ", " + std::to_string(file->tensors().size()) + " tensors)";
      }
    return "none (config only)";
  };

  std::printf("model: %s\n", o.dir.c_str());
  auto joined = [](const std::vector<std::string>& v) {
    std::string out;
    for (const auto& x : v) out += (out.empty() ? "" : ", ") + x;
    return out;
  };
  std::printf("manifest: U-Net input %s, output %s; depth latent from %s; processing %d px, %s\n",
              joined(manifest.unet_input_order).c_str(), joined(manifest.unet_output_order).c_str(),
              manifest.depth_from_noise() ? "noise" : "the image latent", manifest.processing_res,
              manifest.letterbox() ? "letterboxed (aspect kept)" : "squashed (aspect not kept)");
  std::printf("U-Net (UNet2DConditionModel): in %lld, out %lld, cross-attention %lld, %s projection, groups %d\n",
              static_cast<long long>(ucfg.in_channels), static_cast<long long>(ucfg.out_channels),
              static_cast<long long>(ucfg.cross_attention_dim), ucfg.use_linear_projection ? "linear" : "conv",
              ucfg.norm_num_groups);
  const size_t n = ucfg.block_out_channels.size();
  for (size_t i = 0; i < n; ++i) {
    long long ch = ucfg.block_out_channels[i], heads = ucfg.heads[i];
    bool attn = ucfg.down_block_types[i] == "CrossAttnDownBlock2D";
    std::printf("  down_blocks.%zu %-20s %5lld ch, %d resnets%s\n", i, ucfg.down_block_types[i].c_str(), ch,
                ucfg.layers_per_block,
                attn ? (", " + std::to_string(heads) + " heads x " + std::to_string(ch / heads)).c_str() : "");
  }
  std::printf("  mid_block     UNetMidBlock2DCrossAttn %5lld ch, %lld heads x %lld\n",
              static_cast<long long>(ucfg.block_out_channels.back()), static_cast<long long>(ucfg.heads.back()),
              static_cast<long long>(ucfg.block_out_channels.back() / ucfg.heads.back()));
  for (size_t i = 0; i < n; ++i)
    std::printf("  up_blocks.%zu   %-20s %5lld ch, %d resnets\n", i, ucfg.up_block_types[i].c_str(),
                static_cast<long long>(ucfg.block_out_channels[n - 1 - i]), ucfg.layers_per_block + 1);
  std::printf("VAE (AutoencoderKL): latent %lld channels, factor %lld, blocks",
              static_cast<long long>(vcfg.latent_channels), static_cast<long long>(f));
  for (int64_t ch : vcfg.block_out_channels) std::printf(" %lld", static_cast<long long>(ch));
  std::printf(", %d resnets per block, scaling factor %g\n", vcfg.layers_per_block, vcfg.scaling_factor);

  // Each stage's graph with shape-only weights at the requested size, as the pipeline
  // builds it (diffusion/memory_plan.h).
  const int64_t h = H / f, w = W / f, E = o.batch;
  const diffusion::StageMemory u = diffusion::unet_memory(ucfg, dt, E, h, w, 2, kernels);
  const diffusion::StageMemory enc = diffusion::encoder_memory(vcfg, dt, H, W, kernels);
  const diffusion::StageMemory dec = diffusion::decoder_memory(vcfg, dt, h, w, kernels);
  const GraphMemory &mu = u.memory, &me = enc.memory, &md = dec.memory;

  std::printf("parameters: U-Net %s (checkpoint: %s)\n", with_commas(u.parameters).c_str(),
              checkpoint("unet").c_str());
  std::printf("            VAE %s = encoder %s + decoder %s (checkpoint: %s)\n",
              with_commas(enc.parameters + dec.parameters).c_str(), with_commas(enc.parameters).c_str(),
              with_commas(dec.parameters).c_str(), checkpoint("vae").c_str());
  std::printf("device memory, %s, %s kernels, %lldx%lld (latent %lldx%lld), ensemble batch %lld:\n", o.precision.c_str(),
              cpu ? "cpu" : "gpu",
              static_cast<long long>(W), static_cast<long long>(H), static_cast<long long>(w), static_cast<long long>(h),
              static_cast<long long>(E));
  auto row = [](const char* what, const GraphMemory& m) {
    std::printf("  %-28s weights %9s  activations %9s  inputs/outputs %9s\n", what, mib(m.parameter_bytes).c_str(),
                mib(m.activation_bytes).c_str(), mib(m.io_bytes).c_str());
  };
  row("U-Net step (whole batch)", mu);
  row("VAE encode (one image)", me);
  row("VAE decode (one member)", md);
  uint64_t weights = mu.parameter_bytes + me.parameter_bytes + md.parameter_bytes;
  uint64_t peak = weights + std::max({mu.activation_bytes + mu.io_bytes, me.activation_bytes + me.io_bytes,
                                      md.activation_bytes + md.io_bytes});
  std::printf("  all three stages side by side: about %s\n", mib(peak).c_str());
  if (o.max_device_memory_gib > 0) {
    diffusion::PlanRequest req;
    req.height = H, req.width = W, req.ensemble = E, req.budget = static_cast<uint64_t>(o.max_device_memory_gib * (1ull << 30));
    req.kernels = kernels;
    if (device) {
      const vk::DeviceLimits& lim = device->limits();
      req.max_activation_elements = diffusion::activation_limit(lim.max_texel_buffer_elements, lim.min_texel_offset_alignment);
    }
    const diffusion::RunPlan plan = diffusion::plan_run(ucfg, vcfg, dt, req);
    std::printf("  plan within %.3g GiB: %s\n", o.max_device_memory_gib, plan.describe(E, h, w).c_str());
    if (device)
      std::printf("  for %s: %llu elements a binding at most\n", device->info().name.c_str(),
                  static_cast<unsigned long long>(device->limits().max_texel_buffer_elements));
    else
      std::printf("  (no device's per-binding limit applied: --device D plans for D, which may tile the decode)\n");
  }
}

}  // namespace

void add_info_command(CLI::App& app) {
  auto o = std::make_shared<InfoOptions>();
  CLI::App* cmd = app.add_subcommand("info", "Vulkan devices; with DIR, a model folder's architecture and memory needs");
  cmd->add_option("DIR", o->dir, "a DiffCalib model folder (unet/, vae/, ...)");
  cmd->add_option("--device", o->device,
                  "device index or name substring (default: DIFFCALIB_DEVICE, then best); with DIR, plan for that "
                  "device (its kernels and per-binding limit)");
  cmd->add_option("--processing-res", o->processing_res, "N or WxH (default: the folder's diffcalib.json, else 768)");
  cmd->add_option("--batch", o->batch, "ensemble members per U-Net batch (default 10)")->check(integer_in(1, 1000));
  cmd->add_option("--precision", o->precision, "fp16 | fp32 (default fp16)");
  cmd->add_option("--kernels", o->kernels,
                  "gpu | cpu | coopmat: memory of the GPU kernels (default), of CPU devices' (Winograd weights in fp32: "
                  "4x, 8x in fp16) or of matrix units' (as gpu); not with --device");
  cmd->add_option("--max-device-memory", o->max_device_memory_gib,
                  "GiB: show how a run fits this budget (members per U-Net call, VAE decode tiles)")
      ->check(finite_in(0, 1e6));
  cmd->add_flag("--check", o->check,
                 "without DIR: also run each kernel family on the device in fp32 and fp16 against its CPU "
                 "reference; exit 1 if one differs");
  cmd->callback([o] {
    check(!o->check || o->dir.empty(), "--check checks the device, not a model folder: give it without DIR");
    if (o->dir.empty())
      print_devices(*o);
    else
      print_model(*o);
  });
}

}  // namespace diffcalib::app
