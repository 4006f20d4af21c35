#include "calib/calibrator.h"


#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>

#include "calib/collection.h"
#include "calib/outputs.h"
#include "calib/pointcloud.h"
#include "engine/diffusion/model_import.h"
#include "engine/error.h"
#include "engine/util/sha256.h"

namespace diffcalib::calib {

namespace fs = std::filesystem;

nlohmann::json camera_json(const Intrinsics& k) {
  return {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}, {"width", k.width}, {"height", k.height},
          {"fov_x_deg", k.fov_x_deg()}, {"fov_y_deg", k.fov_y_deg()}};
}

ImageInfo ImageInfo::of(const io::LoadedImage& img) {
  ImageInfo i;
  i.width = img.width, i.height = img.height;
  i.orientation = img.orientation;
  // the focal length in pixels: from the 35 mm equivalent, or from the focal length and
  // the focal-plane resolution
  if (img.focal_length_35mm > 0)
    i.exif_focal_px = img.focal_length_35mm / 36.0 * static_cast<double>(std::max(img.width, img.height));
  else if (img.focal_length_mm > 0 && img.focal_plane_x_res > 0 && img.focal_plane_unit_mm > 0)
    i.exif_focal_px = img.focal_length_mm * img.focal_plane_x_res / img.focal_plane_unit_mm;
  return i;
}

const char* solver_name(SolverKind s) { return s == SolverKind::one_dof ? "1dof" : "4dof"; }

SolverOptions solver_options(bool reference_quirks, double aspect) {
  SolverOptions o;
  if (reference_quirks) {  // the reference: 8-bit map, fixed 4/3 aspect, no refinement
    o.quantize_8bit = true;
    o.refine = false;
    o.aspect = 4.0 / 3.0;
  } else {
    o.aspect = aspect;
  }
  return o;
}

Solution solve_maps(SolverKind kind, const std::vector<HostTensor>& maps, const SolverOptions& o) {
  return kind == SolverKind::one_dof ? solve_1dof(maps, o) : solve_4dof(maps, o);
}

std::string default_model_folder() {
  if (const char* env = std::getenv("DIFFCALIB_MODEL")) return env;
  std::error_code ec;
  const fs::path exe = fs::read_symlink("/proc/self/exe", ec);
  std::vector<fs::path> candidates = {
      exe.parent_path().parent_path() / "models" / "diffcalib-default",  // the build tree
      exe.parent_path().parent_path() / "share" / "diffcalib" / "models" / "diffcalib-default"};  // beside bin/
#ifdef DIFFCALIB_INSTALLED_MODEL
  candidates.emplace_back(DIFFCALIB_INSTALLED_MODEL);  // the install prefix the library was built for
#endif
  for (const fs::path& p : candidates)
    if (fs::exists(p / "unet" / "config.json")) return p.string();
  throw ParameterError("model", "is not given and no default model was found (set DIFFCALIB_MODEL or give a model folder)");
}

namespace {

RuntimeOptions runtime_options(const CalibratorOptions& o) {
  RuntimeOptions ro;
  ro.context.device = o.device;
  ro.max_device_memory = o.max_device_memory;
  return ro;
}

}  // namespace

Calibrator::Calibrator(const CalibratorOptions& o) : own_rt_(std::make_unique<Runtime>(runtime_options(o))) {
  model_ = o.model.empty() ? default_model_folder() : o.model;
  pipe_ = std::make_unique<diffusion::Pipeline>(*own_rt_, model_, o.precision);
  precision_ = o.precision;
  identity_ = diffusion::identify_model(model_).line();
}

Calibrator::Calibrator(Runtime& rt, const CalibratorOptions& o) {
  model_ = o.model.empty() ? default_model_folder() : o.model;
  pipe_ = std::make_unique<diffusion::Pipeline>(rt, model_, o.precision);
  precision_ = o.precision;
  identity_ = diffusion::identify_model(model_).line();
}

Calibrator::~Calibrator() = default;

std::pair<int64_t, int64_t> Calibrator::processing_size(const CalibrateOptions& o) const {
  check_parameter((o.processing_width > 0) == (o.processing_height > 0), "processing_size",
                  "needs both a width and a height, or neither");
  const int64_t n = pipe_->manifest().processing_res, f = pipe_->vae_config().downscale();
  const int64_t W = o.processing_width > 0 ? o.processing_width : n, H = o.processing_height > 0 ? o.processing_height : n;
  check_parameter(W % f == 0 && H % f == 0, "processing_size", W, "x", H, " must be a multiple of ", f);
  return {W, H};
}

void Calibrator::check_options(const CalibrateOptions& o) const {
  check_parameter(o.steps >= 1, "steps", "must be at least 1, not ", o.steps);
  check_parameter(o.ensemble >= 1, "ensemble", "must be at least 1, not ", o.ensemble);
  pipe_->scheduler().timesteps(o.steps);
  const auto [W, H] = processing_size(o);
  // the memory plan too, before an image is framed at a size no device could run
  pipe_->plan(H, W, o.ensemble, o.max_batch);
}

std::string Calibrator::fingerprint(const CalibrateOptions& o, const std::string& input_sha256) const {
  if (model_fingerprint_.empty()) model_fingerprint_ = model_fingerprint(model_);
  const auto [W, H] = processing_size(o);
  nlohmann::json options = {{"steps", o.steps},
                            {"ensemble", o.ensemble},
                            {"seed", o.seed},
                            {"processing", {W, H}},
                            {"precision", precision_ == DType::f16 ? "fp16" : "fp32"},
                            {"solver", solver_name(o.solver)},
                            {"reference_quirks", o.reference_quirks},
                            {"accept_damaged", o.accept_damaged}};
  if (o.noise) {  // the latents replace the seed
    util::Sha256 h;
    h.update(o.noise->data.data(), o.noise->data.size() * sizeof(float));
    options["noise"] = h.hex();
  }
  return result_fingerprint(model_fingerprint_, options, input_sha256);
}

Inference Calibrator::infer(const io::LoadedImage& image, const CalibrateOptions& o,
                            const diffusion::ProgressFn& progress) {
  check_options(o);
  const int64_t f = std::max(1, image.reduction);  // a large image read reduced (io::LoadedImage)
  check(image.rgb.shape.size() == 3 && image.rgb.shape[0] == 3 && image.rgb.shape[1] == (image.height + f - 1) / f &&
            image.rgb.shape[2] == (image.width + f - 1) / f,
        "calibrate: the image must be [3, height, width] with its width and height set, not ", image.rgb.shape);
  const auto [W, H] = processing_size(o);
  auto [canvas, region] = pipe_->frame(image.rgb, W, H);
  diffusion::RunOptions ro;
  ro.region = region;
  ro.steps = o.steps;
  ro.ensemble = o.ensemble;
  ro.seed = o.seed;
  ro.max_batch = o.max_batch;
  ro.noise = o.noise;
  ro.progress = progress;
  Inference r;
  r.image = ImageInfo::of(image);
  r.run = pipe_->run(canvas, ro);
  r.colour = diffusion::crop_chw(canvas, region);
  for (float& v : r.colour.data) v = (v + 1.0f) / 2.0f;
  r.letterbox = pipe_->manifest().letterbox();
  r.canvas_width = W, r.canvas_height = H;
  r.region = region;
  r.aspect = (static_cast<double>(region.height) / static_cast<double>(image.height)) /
             (static_cast<double>(region.width) / static_cast<double>(image.width));
  r.options = o;
  r.options.noise.reset();
  r.from_noise_file = o.noise.has_value();
  r.pcd_model = pipe_->manifest().depth_from_noise();
  r.model_folder = model_;
  r.model_identity = identity_;
  return r;
}

Calibration Calibrator::solve(Inference inference) const {
  const Solution s = solve_maps(inference.options.solver, {inference.run.incident},
                                solver_options(inference.options.reference_quirks, inference.aspect));
  return finish(std::move(inference), s, false);
}

std::vector<Calibration> Calibrator::solve_shared(std::vector<Inference> inferences) const {
  check(!inferences.empty(), "solve_shared: no images");
  const Inference& first = inferences[0];
  std::vector<HostTensor> maps;
  for (size_t i = 0; i < inferences.size(); ++i) {
    const Inference& r = inferences[i];
    auto name = [i](const Inference& x) { return x.source.empty() ? "image " + std::to_string(i) : x.source; };
    check(r.image.width == first.image.width && r.image.height == first.image.height, "one-camera solve: ", name(r), " is ",
          r.image.width, "x", r.image.height, " but ", first.source.empty() ? "image 0" : first.source, " is ",
          first.image.width, "x", first.image.height, " (one camera means one image size)");
    maps.push_back(r.run.incident);
  }
  const Solution s = solve_maps(first.options.solver, maps, solver_options(first.options.reference_quirks, first.aspect));
  std::vector<Calibration> out;
  for (Inference& r : inferences) out.push_back(finish(std::move(r), s, true));
  return out;
}

Calibration Calibrator::finish(Inference inference, const Solution& s, bool shared) const {
  Calibration c;
  static_cast<Inference&>(c) = std::move(inference);
  c.solution = s;
  c.k = c.solution.k.rescaled(c.image.width, c.image.height);
  // a map that no pinhole camera makes (a broken model, a canvas too small to show
  // one) is not a result
  const std::string impossible = impossible_camera(c.k);
  check(impossible.empty(), c.source.empty() ? std::string("the image") : c.source, ": no camera: ", impossible,
        "; the incident map does not describe a pinhole camera");
  c.warnings = camera_warnings(c.k);
  c.shared = shared;
  const std::vector<HostTensor>& members = c.run.member_incident;
  if (c.options.member_spread && !members.empty()) {
    double sx = 0, sxx = 0, sy = 0, syy = 0;
    const SolverOptions so = solver_options(c.options.reference_quirks, c.aspect);
    for (const HostTensor& m : members) {
      const Intrinsics mk = solve_maps(c.options.solver, {m}, so).k.rescaled(c.image.width, c.image.height);
      sx += mk.fx, sxx += mk.fx * mk.fx, sy += mk.fy, syy += mk.fy * mk.fy;
    }
    const double n = static_cast<double>(members.size());
    auto stdev = [n](double s1, double s2) { return n > 1 ? std::sqrt(std::max(0.0, s2 / n - (s1 / n) * (s1 / n))) : 0.0; };
    c.fx_std = stdev(sx, sxx), c.fy_std = stdev(sy, syy);
  }
  if (!c.options.keep_member_maps) c.run.member_incident = {};
  return c;
}

Calibration Calibrator::calibrate(const io::LoadedImage& image, const CalibrateOptions& o,
                                  const diffusion::ProgressFn& progress) {
  return solve(infer(image, o, progress));
}

Calibration Calibrator::calibrate_file(const std::string& path, const CalibrateOptions& o,
                                       const diffusion::ProgressFn& progress) {
  Inference r = infer(io::load_image(path, o.max_pixels, o.accept_damaged), o, progress);
  r.source = path;
  return solve(std::move(r));
}

std::vector<Calibration> Calibrator::calibrate_shared(const std::vector<io::LoadedImage>& images,
                                                      const CalibrateOptions& o, const diffusion::ProgressFn& progress) {
  check(!images.empty(), "calibrate_shared: no images");
  for (const io::LoadedImage& img : images)  // before any work
    check(img.width == images[0].width && img.height == images[0].height, "one-camera calibration: an image is ", img.width, "x",
          img.height, " but the first is ", images[0].width, "x", images[0].height, " (one camera means one image size)");
  std::vector<Inference> runs;
  for (const io::LoadedImage& img : images) runs.push_back(infer(img, o, progress));
  return solve_shared(std::move(runs));
}

nlohmann::json Calibration::intrinsics_json() const {
  nlohmann::json j = camera_json(k);
  j["solver"] = solver_name(options.solver);
  j["shared"] = shared;
  j["inlier_ratio_x"] = solution.inlier_ratio_x;
  j["inlier_ratio_y"] = solution.inlier_ratio_y;
  j["processing"] = camera_json(solution.k);
  // how the image met the network's canvas: the processing intrinsics are the region's
  j["framing"] = {{"resize", letterbox ? "letterbox" : "squash"},
                  {"canvas", {canvas_width, canvas_height}},
                  {"region", {region.x, region.y, region.width, region.height}}};
  j["ensemble"] = {{"members", options.ensemble}, {"fx_std", fx_std}, {"fy_std", fy_std}};
  j["steps"] = options.steps;
  j["seed"] = from_noise_file ? nlohmann::json(nullptr) : nlohmann::json(options.seed);
  j["reference_quirks"] = options.reference_quirks;
  if (!warnings.empty()) j["warnings"] = warnings;
  const DepthToPoints dp;
  j["depth_to_points"] = {{"method", "affine: z = near + (far - near) * min-max normalised depth"},
                          {"depth", pcd_model ? "members aligned (scale, shift) and median-reduced" : "depth.npy"},
                          {"near", dp.near},
                          {"far", dp.far}, {"units", "relative"}, {"frame", "processing size, OpenCV camera axes"}};
  j["image"] = {{"path", source}, {"width", image.width}, {"height", image.height},
                {"exif_orientation", image.orientation}};
  if (image.exif_focal_px > 0) j["exif_focal_px"] = image.exif_focal_px;
  j["model"] = {{"folder", model_folder}, {"identity", model_identity}};
  if (!fingerprint.empty()) j["fingerprint"] = fingerprint;
  return j;
}

PointCloud Calibration::points() const { return make_point_cloud(points_depth(), colour, solution.k); }

nlohmann::json Calibration::write(const std::string& dir) const {
  CalibrationResult r;
  r.k = k;
  r.incident = run.incident;
  r.depth = run.depth;
  r.points_depth = points_depth();
  r.processing_k = solution.k;
  r.colour = colour;
  r.intrinsics = intrinsics_json();
  return write_outputs(dir, r);
}

}  // namespace diffcalib::calib
