// From the official DiffCalib release to a model folder (`diffcalib model import`),
// and the check of such a folder (`diffcalib model check`). The release is the
// Stable Diffusion 2.1 base in diffusers layout (only its vae/ and scheduler/ are
// used), the fine-tuned U-Net as a folder or the release's zip (diffcalib-best or
// diffcalib-pcd), and empty_text_embed.pt. docs/cli-and-model.md has the layout.
#pragma once
#include <cstdint>
#include <functional>
#include <string>

#include "engine/graph/tensor.h"

namespace diffcalib::diffusion {

struct ImportOptions {
  std::string base;        // the SD-2.1 folder: vae/ and scheduler/ are taken from it
  std::string unet;        // the DiffCalib U-Net: a folder holding unet/ (or being it), or the release's .zip
  std::string text_embed;  // empty_text_embed.pt (or .safetensors / .npy)
  std::string variant;     // "best" or "pcd": the U-Net's channel conventions (diffcalib.json)
  std::string out;         // the new folder; must not exist
  DType precision = DType::f32;  // how the weights are stored (fp16 halves the folder)
  // Says what it is doing, a line at a time (the command line prints it).
  std::function<void(const std::string&)> progress;
};

// What a model folder is, for `model check`, `calibrate --json` and the logs.
struct ModelIdentity {
  std::string variant;    // "best", "pcd", or empty where diffcalib.json does not say
  std::string precision;  // the U-Net file's: "fp32", "fp16" or "bf16"
  int processing_res = 768;
  uint64_t bytes = 0;     // of the folder's files
  int files_hashed = 0;   // files whose SHA-256 matched diffcalib.json (check_model only)
  // "variant best, fp16 weights, 768 px, 1.73 GB"
  std::string line() const;
};

// Builds `o.out` from the release's parts: each checkpoint converted to
// safetensors (a pickled .bin read by the restricted reader, never run), stored in
// o.precision, every tensor shape-checked against its config, diffcalib.json
// written for the variant with the SHA-256 of every source and of every file
// written. Refuses, with one line, a base or U-Net of the wrong architecture (a
// U-Net that does not take 12 channels: the SD-2.1 base's own takes 4). Works in
// a staging folder beside o.out and renames it into place: a failed import
// leaves nothing.
ModelIdentity import_model(const ImportOptions& o);

// Verifies a folder: its manifest, configs and tensor shapes as the pipeline
// opens them, and every file's SHA-256 that diffcalib.json records. Throws
// diffcalib::Error naming the first problem.
ModelIdentity check_model(const std::string& folder);

// The identity without the hashes or shapes (cheap: calibrate reports it).
ModelIdentity identify_model(const std::string& folder);

}  // namespace diffcalib::diffusion
