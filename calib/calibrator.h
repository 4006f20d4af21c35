// The engine as a library: open a model once, calibrate many images. This is
// what `diffcalib calibrate` and `diffcalib eval` run; rendering tools embed it
// the same way (docs/embedding.md). A Calibrator is not thread-safe: use one
// per thread, on one shared Runtime or each on its own.
//
//   diffcalib::calib::Calibrator cal({.model = "models/diffcalib-default"});
//   auto c = cal.calibrate_file("photo.jpg");
//   c.k.fx, c.k.fy, c.k.cx, c.k.cy;  // at the photo's size
//   c.write("out");                   // intrinsics.json, maps, point cloud, glTF
#pragma once
#include <nlohmann/json.hpp>

#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "calib/intrinsics.h"
#include "calib/pointcloud.h"
#include "calib/solver.h"
#include "engine/diffusion/pipeline.h"
#include "engine/io/image.h"
#include "engine/runtime.h"

namespace diffcalib::calib {

enum class SolverKind { four_dof, one_dof };
const char* solver_name(SolverKind s);  // "4dof", "1dof"

struct CalibratorOptions {
  std::string model;                // model folder (docs/cli-and-model.md); empty: default_model_folder()
  DType precision = DType::f32;
  std::string device;               // Vulkan device index or name substring; empty: the best one
  uint64_t max_device_memory = 0;   // bytes; 0: the device heap (3/4 of RAM on CPU devices)
};

struct CalibrateOptions {
  int steps = 10, ensemble = 10;
  uint64_t seed = 42;
  std::optional<HostTensor> noise;  // [E, C, h, w] initial latents instead of the seeded generator
  int max_batch = 0;                // members per U-Net call; 0: as many as fit the memory budget
  int64_t processing_width = 0, processing_height = 0;  // 0: the model's processing size
  SolverKind solver = SolverKind::four_dof;
  bool reference_quirks = false;    // the published solver: 8-bit map, aspect 4/3, no refinement
  bool member_spread = true;        // solve each member's map alone for fx_std, fy_std
  bool keep_member_maps = false;    // keep run.member_incident in the Calibration (E maps: 70 MB at 768 x 10)
  uint64_t max_pixels = 100'000'000;  // calibrate_file refuses larger images before decoding
  bool accept_damaged = false;        // calibrate_file reads what it can of a damaged image (io::load_image)
};

// What a calibration keeps of its input image (not the pixels).
struct ImageInfo {
  int64_t width = 0, height = 0;    // as displayed (EXIF orientation applied)
  int orientation = 1;              // the EXIF orientation that was applied
  double exif_focal_px = 0;         // the focal length the EXIF implies, in pixels (0: none)
  static ImageInfo of(const io::LoadedImage& image);
};

// The network's part of a calibration: the maps of one image and how it met the canvas.
struct Inference {
  std::string source;               // the image's path (intrinsics.json "image"), when it came from a file
  ImageInfo image;
  diffusion::RunResult run;         // incident map, depth, member maps, timings, memory plan
  HostTensor colour;                // [3, h, w] in [0, 1]: the image as resized onto the canvas (its region)
  bool letterbox = false;
  int64_t canvas_width = 0, canvas_height = 0;
  diffusion::Region region;         // the image's region of the canvas: the maps' size
  double aspect = 1;                // fy / fx of a square-pixel camera after the resize
  CalibrateOptions options;         // what it was run with (noise dropped)
  bool from_noise_file = false;
  bool pcd_model = false;           // the model's depth latent starts from noise (its points use aligned depth)
  std::string model_folder;         // the model, and what it is (diffusion::ModelIdentity::line)
  std::string model_identity;
};

struct Calibration : Inference {
  Intrinsics k;                     // at the input image's size
  Solution solution;                // at processing size (the region), with inlier ratios
  double fx_std = 0, fy_std = 0;    // over the members, each map solved alone (input size)
  bool shared = false;              // solved together with other images of one camera
  // What is suspect about the camera (camera_warnings): intrinsics.json "warnings",
  // and one stderr line each from the command line.
  std::vector<std::string> warnings;
  // What made it (Calibrator::fingerprint): intrinsics.json "fingerprint", which
  // --resume checks; empty: not recorded.
  std::string fingerprint;

  // intrinsics.json (docs/cli-and-model.md).
  nlohmann::json intrinsics_json() const;
  // The coloured point cloud of points.ply and scene.glb (calib/pointcloud.h).
  PointCloud points() const;
  // The depth that cloud is made from: the pcd convention's aligned, median-reduced
  // members (docs/reference.md step 7), else depth.npy's.
  const HostTensor& points_depth() const { return pcd_model ? run.depth_aligned : run.depth; }
  // Every output file into dir (staged, intrinsics.json last; calib/outputs.h);
  // returns the intrinsics.json it wrote (with the files' sizes).
  nlohmann::json write(const std::string& dir) const;
};

class Calibrator {
 public:
  explicit Calibrator(const CalibratorOptions& o = {});
  // On a runtime the caller owns and may share between Calibrators (one per thread).
  Calibrator(Runtime& rt, const CalibratorOptions& o = {});
  ~Calibrator();
  Calibrator(const Calibrator&) = delete;
  Calibrator& operator=(const Calibrator&) = delete;

  // progress: see diffusion::ProgressFn; returning false throws Cancelled, and the
  // Calibrator stays usable.
  Calibration calibrate(const io::LoadedImage& image, const CalibrateOptions& o = {},
                        const diffusion::ProgressFn& progress = {});
  // The same from an image file (io::load_image: PNG, JPEG, EXR, ..., EXIF orientation applied).
  Calibration calibrate_file(const std::string& path, const CalibrateOptions& o = {},
                             const diffusion::ProgressFn& progress = {});
  // Several images of one camera (one size): their maps pooled into one solve.
  std::vector<Calibration> calibrate_shared(const std::vector<io::LoadedImage>& images, const CalibrateOptions& o = {},
                                            const diffusion::ProgressFn& progress = {});
  // The network alone; solve() or the solvers (calib/solver.h) take it from there.
  Inference infer(const io::LoadedImage& image, const CalibrateOptions& o = {},
                  const diffusion::ProgressFn& progress = {});
  // Intrinsics from the inference's own map.
  Calibration solve(Inference inference) const;
  // Intrinsics of several inferences of one camera (one image size) from all their
  // maps at once, each marked shared.
  std::vector<Calibration> solve_shared(std::vector<Inference> inferences) const;

  diffusion::Pipeline& pipeline() { return *pipe_; }
  const std::string& model() const { return model_; }
  // The processing size o asks for on this model, {W, H}; checks it is a multiple
  // of the VAE's factor.
  std::pair<int64_t, int64_t> processing_size(const CalibrateOptions& o) const;
  // Refuses what this model cannot run (members, steps, processing size) before any work.
  void check_options(const CalibrateOptions& o) const;
  // The fingerprint of a result of this model and precision, run with o on an input
  // whose bytes have this SHA-256 (calib/collection.h): the model's files and the
  // options that change a result, not the device or the batch size.
  std::string fingerprint(const CalibrateOptions& o, const std::string& input_sha256) const;

 private:
  Calibration finish(Inference inference, const Solution& s, bool shared) const;

  std::unique_ptr<Runtime> own_rt_;  // when the calibrator made its runtime
  std::string model_;
  std::string identity_;  // diffusion::identify_model(model_).line()
  DType precision_;
  mutable std::string model_fingerprint_;  // computed when first asked for
  std::unique_ptr<diffusion::Pipeline> pipe_;
};

// fx fy cx cy width height fov_x_deg fov_y_deg, as intrinsics.json writes a camera.
nlohmann::json camera_json(const Intrinsics& k);
// The solver settings calibrate uses for a map of this resize aspect.
SolverOptions solver_options(bool reference_quirks, double aspect);
Solution solve_maps(SolverKind kind, const std::vector<HostTensor>& maps, const SolverOptions& o);

// The shipped model: DIFFCALIB_MODEL, else models/diffcalib-default beside the build
// tree or under the install prefix of the running executable, else where the
// library's install prefix puts it (share/diffcalib/models); throws when none exists.
std::string default_model_folder();

}  // namespace diffcalib::calib
