// `diffcalib model import` (the official release to a model folder) and `diffcalib
// model check` (what a folder is, its hashes and shapes verified).
#include <cstdio>
#include <memory>
#include <string>

#include "apps/commands.h"
#include "engine/diffusion/model_import.h"
#include "engine/error.h"

namespace diffcalib::app {

namespace {

struct ImportArgs {
  diffusion::ImportOptions o;
  std::string precision = "fp32";
  bool quiet = false;
};

void run_import(ImportArgs& a) {
  check(a.precision == "fp32" || a.precision == "fp16", "--precision must be fp16 or fp32, not '", a.precision, "'");
  a.o.precision = a.precision == "fp16" ? DType::f16 : DType::f32;
  if (!a.quiet) a.o.progress = [](const std::string& line) { std::fprintf(stderr, "model import: %s\n", line.c_str()); };
  const diffusion::ModelIdentity id = diffusion::import_model(a.o);
  std::printf("%s: %s\n", a.o.out.c_str(), id.line().c_str());
}

void run_check(const std::string& dir) {
  const diffusion::ModelIdentity id = diffusion::check_model(dir);
  std::printf("%s: %s; every tensor matches its config; %d file%s match diffcalib.json's SHA-256%s\n", dir.c_str(),
              id.line().c_str(), id.files_hashed, id.files_hashed == 1 ? "" : "s",
              id.files_hashed == 0 ? " (it records none: not written by model import)" : "");
}

}  // namespace

void add_model_command(CLI::App& app) {
  CLI::App* m = app.add_subcommand("model", "model folders: import the official DiffCalib release, check a folder");
  m->require_subcommand(1);
  auto a = std::make_shared<ImportArgs>();
  CLI::App* i = m->add_subcommand("import", "build a model folder from the release's parts (docs/cli-and-model.md)");
  i->add_option("--base", a->o.base, "the Stable Diffusion 2.1 folder (diffusers layout; its vae/ and scheduler/)")
      ->required();
  i->add_option("--unet", a->o.unet, "the DiffCalib U-Net: diffcalib-best.zip / diffcalib-pcd.zip, or its folder")
      ->required();
  i->add_option("--text-embed", a->o.text_embed, "empty_text_embed.pt from the DiffCalib repository")->required();
  i->add_option("--variant", a->o.variant, "best | pcd: which release the U-Net is (they differ in channel order)")
      ->required();
  i->add_option("--out", a->o.out, "the new model folder (must not exist)")->required();
  i->add_option("--precision", a->precision, "fp32 | fp16: how the weights are stored (fp16 halves the folder)");
  i->add_flag("--quiet", a->quiet, "no progress on stderr");
  i->callback([a] { run_import(*a); });
  auto dir = std::make_shared<std::string>();
  CLI::App* c = m->add_subcommand("check", "verify a model folder: manifest, configs, tensor shapes, file hashes");
  c->add_option("DIR", *dir, "the model folder")->required();
  c->callback([dir] { run_check(*dir); });
}

}  // namespace diffcalib::app
