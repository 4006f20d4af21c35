#include "engine/diffusion/model_import.h"

#include <unistd.h>

#include <nlohmann/json.hpp>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <vector>

#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/io/config.h"
#include "engine/io/tensor_file.h"
#include "engine/io/zip.h"
#include "engine/models/unet.h"
#include "engine/models/vae.h"
#include "engine/models/weights.h"
#include "engine/util/sha256.h"

namespace diffcalib::diffusion {

namespace fs = std::filesystem;

namespace {

constexpr const char* kWeights = "diffusion_pytorch_model.safetensors";

// The checkpoint file of a diffusers model folder (safetensors before .bin), or empty.
std::string checkpoint_in(const fs::path& dir) {
  for (const char* name : {"diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin"})
    if (fs::is_regular_file(dir / name)) return (dir / name).string();
  return "";
}

// Removes a staging folder unless the import got to its rename.
class Staging {
 public:
  explicit Staging(fs::path dir) : dir_(std::move(dir)) {
    std::error_code ec;
    fs::remove_all(dir_, ec);
    check(fs::create_directories(dir_, ec) && !ec, dir_.string(), ": cannot create the staging folder");
  }
  ~Staging() {
    std::error_code ec;
    if (!kept_) fs::remove_all(dir_, ec);
  }
  Staging(const Staging&) = delete;
  Staging& operator=(const Staging&) = delete;
  const fs::path& dir() const { return dir_; }
  void keep() { kept_ = true; }

 private:
  fs::path dir_;
  bool kept_ = false;
};

// The U-Net's folder: the given one (with unet/ inside, or being it), or the one
// extracted from the release's zip into `scratch`.
fs::path unet_source(const std::string& given, const fs::path& scratch, std::string* shown) {
  check(fs::exists(given), given, ": not found");
  if (fs::is_directory(given)) {
    const fs::path dir = fs::is_regular_file(fs::path(given) / "unet" / "config.json") ? fs::path(given) / "unet" : fs::path(given);
    check(fs::is_regular_file(dir / "config.json"), given, ": no unet/config.json or config.json (not a U-Net folder)");
    check(!checkpoint_in(dir).empty(), dir.string(), ": no diffusion_pytorch_model.safetensors or .bin");
    return dir;
  }
  io::MappedFile file(given);
  io::ZipArchive zip(file);
  // folders of the archive holding config.json beside a checkpoint; a unet/ one first
  std::vector<std::string> candidates;
  for (const auto& [name, entry] : zip.entries()) {
    const std::string tail = "config.json";
    if (name.size() < tail.size() || name.compare(name.size() - tail.size(), tail.size(), tail) != 0) continue;
    const std::string prefix = name.substr(0, name.size() - tail.size());
    if (!prefix.empty() && prefix.back() != '/') continue;
    if (zip.entries().count(prefix + "diffusion_pytorch_model.safetensors") ||
        zip.entries().count(prefix + "diffusion_pytorch_model.bin"))
      candidates.push_back(prefix);
  }
  check(!candidates.empty(), given,
        ": the archive holds no U-Net (a config.json beside diffusion_pytorch_model.safetensors or .bin)");
  std::string chosen = candidates.front();
  for (const std::string& c : candidates)
    if (c == "unet/" || (c.size() > 5 && c.compare(c.size() - 6, 6, "/unet/") == 0)) {
      chosen = c;
      break;
    }
  fs::create_directories(scratch);
  zip.extract(chosen + "config.json", (scratch / "config.json").string());
  for (const char* name : {"diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin"})
    if (zip.entries().count(chosen + name)) {
      zip.extract(chosen + name, (scratch / name).string());
      *shown = given + ": " + chosen + name;
      break;
    }
  return scratch;
}

// A checkpoint, with errors naming `shown` (the archive and its entry) where the
// file is one unpacked from the release's zip into the staging folder.
std::unique_ptr<io::TensorFile> open_named(const std::string& path, const std::string& shown) {
  try {
    return io::open_tensor_file(path);
  } catch (const Error& e) {
    std::string m = e.what();
    if (shown.empty()) throw;
    for (size_t at = m.find(path); at != std::string::npos; at = m.find(path, at + shown.size()))
      m.replace(at, path.size(), shown);
    throw Error(m);
  }
}

// Every tensor of `from` to dir/diffusion_pytorch_model.safetensors, keys sorted.
void convert_checkpoint(const io::TensorFile& from, const fs::path& dir, DType as) {
  std::vector<std::string> keys;
  for (const auto& [key, t] : from.tensors()) keys.push_back(key);
  io::write_safetensors((dir / kWeights).string(), from, keys, as, {{"format", "pt"}});
}

void copy_into(const fs::path& from, const fs::path& to) {
  std::error_code ec;
  fs::create_directories(to.parent_path(), ec);
  fs::copy_file(from, to, fs::copy_options::overwrite_existing, ec);
  check(!ec, from.string(), ": cannot copy to ", to.string(), " (", ec.message(), ")");
}

uint64_t folder_bytes(const fs::path& dir) {
  uint64_t n = 0;
  for (const auto& e : fs::recursive_directory_iterator(dir))
    if (e.is_regular_file()) n += e.file_size();
  return n;
}

nlohmann::json variant_manifest(const std::string& variant) {
  nlohmann::json m;
  if (variant == "pcd") {  // the depth / point-cloud checkpoint (docs/reference.md)
    m["unet_input_order"] = {"rgb", "incident", "depth"};
    m["depth_latent_init"] = "noise";
  } else {  // the benchmark checkpoint: the engine's defaults
    m["unet_input_order"] = {"rgb", "depth", "incident"};
    m["depth_latent_init"] = "image_latent";
  }
  m["unet_output_order"] = {"incident", "depth"};
  m["processing_res"] = 768;
  m["variant"] = variant;
  return m;
}

void say(const ImportOptions& o, const std::string& line) {
  if (o.progress) o.progress(line);
}

}  // namespace

std::string ModelIdentity::line() const {
  char size[32];
  if (bytes >= 1'000'000'000)
    std::snprintf(size, sizeof size, "%.2f GB", static_cast<double>(bytes) / 1e9);
  else
    std::snprintf(size, sizeof size, "%.1f MB", static_cast<double>(bytes) / 1e6);
  return "variant " + (variant.empty() ? std::string("unnamed") : variant) + ", " + precision + " weights, " +
         std::to_string(processing_res) + " px, " + size;
}

ModelIdentity identify_model(const std::string& folder) {
  const fs::path dir(folder);
  check(fs::is_directory(dir), folder, ": model folder not found");
  const Manifest m = Manifest::load((dir / "diffcalib.json").string());
  ModelIdentity id;
  id.variant = m.variant;
  id.processing_res = m.processing_res;
  id.bytes = folder_bytes(dir);
  const std::string weights = checkpoint_in(dir / "unet");
  check(!weights.empty(), (dir / "unet").string(), ": no diffusion_pytorch_model.safetensors or .bin");
  const auto file = io::open_tensor_file(weights);
  check(!file->tensors().empty(), weights, ": holds no tensors");
  const io::StoredType t = file->tensors().begin()->second.type;
  id.precision = t == io::StoredType::f16 ? "fp16" : t == io::StoredType::bf16 ? "bf16" : t == io::StoredType::f64 ? "fp64" : "fp32";
  return id;
}

ModelIdentity check_model(const std::string& folder) {
  const fs::path dir(folder);
  check_model_folder(folder);
  ModelIdentity id = identify_model(folder);
  const nlohmann::json manifest = io::read_json((dir / "diffcalib.json").string());
  if (manifest.contains("files")) {
    check(manifest["files"].is_object(), folder, "/diffcalib.json: 'files' must map file names to SHA-256 digests");
    for (const auto& [name, digest] : manifest["files"].items()) {
      check(digest.is_string(), folder, "/diffcalib.json: the digest of '", name, "' is not a string");
      const fs::path path = dir / name;
      check(fs::is_regular_file(path), path.string(), ": missing (diffcalib.json lists it)");
      const std::string got = util::sha256_of_file(path.string());
      check(got == digest.get<std::string>(), path.string(), ": its SHA-256 is ", got, ", diffcalib.json records ",
            digest.get<std::string>(), " (the file changed after the import)");
      ++id.files_hashed;
    }
  }
  return id;
}

ModelIdentity import_model(const ImportOptions& o) {
  check(o.variant == "best" || o.variant == "pcd", "--variant must be best or pcd, not '", o.variant, "'");
  check(!o.out.empty(), "--out is required");
  const fs::path out = fs::absolute(o.out), base(o.base);
  check(!fs::exists(out), o.out, ": already exists (model import writes a new folder)");
  check(fs::is_directory(base), o.base, ": the SD-2.1 base folder is not found");
  for (const char* part : {"vae/config.json", "scheduler/scheduler_config.json"})
    check(fs::is_regular_file(base / part), o.base, ": no ", part, " (not a Stable Diffusion folder in diffusers layout)");
  const std::string vae_weights = checkpoint_in(base / "vae");
  check(!vae_weights.empty(), (base / "vae").string(), ": no diffusion_pytorch_model.safetensors or .bin");
  check(fs::is_regular_file(o.text_embed), o.text_embed, ": the empty text embedding is not found");

  Staging staging(out.parent_path() / ("." + out.filename().string() + ".partial-" + std::to_string(::getpid())));
  const fs::path& dir = staging.dir();
  std::string unet_shown;  // how errors name the U-Net's checkpoint when it came zipped
  const fs::path unet_from = unet_source(o.unet, dir / ".unet-source", &unet_shown);

  // the architecture, before anything is converted
  const models::UNetConfig unet_cfg = models::UNetConfig::parse(io::Config::load((unet_from / "config.json").string()));
  const models::VaeConfig vae_cfg = models::VaeConfig::parse(io::Config::load((base / "vae" / "config.json").string()));
  const int64_t L = vae_cfg.latent_channels;
  check(unet_cfg.in_channels == 3 * L && unet_cfg.out_channels == 2 * L, o.unet, ": the U-Net takes ",
        unet_cfg.in_channels, " channels and gives ", unet_cfg.out_channels, "; a DiffCalib U-Net takes ", 3 * L,
        " and gives ", 2 * L, unet_cfg.in_channels == L ? " (this is a Stable Diffusion U-Net, not DiffCalib's)" : "");

  nlohmann::json sources;
  auto source = [&](const std::string& what, const std::string& path) {
    say(o, "hashing " + path);
    sources[what] = {{"path", fs::absolute(path).string()}, {"sha256", util::sha256_of_file(path)}};
  };
  source("unet", fs::is_directory(o.unet) ? checkpoint_in(unet_from) : o.unet);
  source("vae", vae_weights);
  source("scheduler", (base / "scheduler" / "scheduler_config.json").string());
  source("text_embed", o.text_embed);

  say(o, "converting the U-Net (" + (unet_shown.empty() ? checkpoint_in(unet_from) : unet_shown) + ")");
  fs::create_directories(dir / "unet");
  copy_into(unet_from / "config.json", dir / "unet" / "config.json");
  convert_checkpoint(*open_named(checkpoint_in(unet_from), unet_shown), dir / "unet", o.precision);
  fs::remove_all(dir / ".unet-source");
  say(o, "converting the VAE (" + vae_weights + ")");
  fs::create_directories(dir / "vae");
  copy_into(base / "vae" / "config.json", dir / "vae" / "config.json");
  convert_checkpoint(*io::open_tensor_file(vae_weights), dir / "vae", o.precision);
  copy_into(base / "scheduler" / "scheduler_config.json", dir / "scheduler" / "scheduler_config.json");
  if (fs::path(o.text_embed).extension() == ".npy") {
    copy_into(o.text_embed, dir / "empty_text_embed.npy");
  } else {
    const auto embed = io::open_tensor_file(o.text_embed);
    check(embed->tensors().size() == 1, o.text_embed, ": expected one tensor, found ", embed->tensors().size());
    io::write_safetensors((dir / "empty_text_embed.safetensors").string(), *embed, {embed->tensors().begin()->first},
                          DType::f32);
  }

  nlohmann::json manifest = variant_manifest(o.variant);
  manifest["precision"] = o.precision == DType::f16 ? "fp16" : "fp32";
  manifest["sources"] = sources;
  nlohmann::json files = nlohmann::json::object();
  for (const auto& e : fs::recursive_directory_iterator(dir))
    if (e.is_regular_file()) files[fs::relative(e.path(), dir).generic_string()] = util::sha256_of_file(e.path().string());
  manifest["files"] = files;
  {
    std::ofstream f(dir / "diffcalib.json");
    f << manifest.dump(2) << "\n";
    check(static_cast<bool>(f), (dir / "diffcalib.json").string(), ": write error");
  }
  say(o, "checking every tensor against its config");
  check_model_folder(dir.string());
  std::error_code ec;
  fs::rename(dir, out, ec);
  check(!ec, o.out, ": cannot move the finished folder into place (", ec.message(), ")");
  staging.keep();
  return identify_model(out.string());
}

}  // namespace diffcalib::diffusion
