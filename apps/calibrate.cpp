// `diffcalib calibrate IMAGE...` (the main job) and `diffcalib solve INCIDENT`.
#include <fcntl.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>

#include "apps/commands.h"
#include "apps/options.h"
#include "calib/outputs.h"
#include "calib/pointcloud.h"
#include "calib/solver.h"
#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"

namespace diffcalib::app {

namespace fs = std::filesystem;

// The shipped model: DIFFCALIB_MODEL, else models/diffcalib-default beside the build
// tree or the install prefix of the executable.
std::string default_model() {
  if (const char* env = std::getenv("DIFFCALIB_MODEL")) return env;
  std::error_code ec;
  fs::path exe = fs::read_symlink("/proc/self/exe", ec);
  for (const fs::path& p : {exe.parent_path().parent_path() / "models" / "diffcalib-default",  // build tree
                            exe.parent_path().parent_path() / "share" / "diffcalib" / "models" / "diffcalib-default"})
    if (fs::exists(p / "unet" / "config.json")) return p.string();
  fail("no --model given and no default model found (set DIFFCALIB_MODEL or pass --model DIR)");
}

namespace {

struct CalibrateOptions {
  std::vector<std::string> images;
  std::string model, out = "diffcalib-out", noise, processing_res, precision = "fp32", solver = "4dof", device;
  int steps = 10, ensemble = 10, batch = 0;
  uint64_t seed = 42;
  double max_pixels = 100e6;
  double max_device_memory_gib = 0;
  bool json = false, quiet = false, reference_quirks = false, shared = false;
};

calib::SolverOptions solver_options(bool quirks, double aspect) {
  calib::SolverOptions o;
  if (quirks) {  // the reference: 8-bit map, fixed 4/3 aspect, no refinement
    o.quantize_8bit = true;
    o.refine = false;
    o.aspect = 4.0 / 3.0;
  } else {
    o.aspect = aspect;
  }
  return o;
}

nlohmann::json intrinsics_json(const calib::Intrinsics& k) {
  return {{"fx", k.fx}, {"fy", k.fy}, {"cx", k.cx}, {"cy", k.cy}, {"width", k.width}, {"height", k.height},
          {"fov_x_deg", k.fov_x_deg()}, {"fov_y_deg", k.fov_y_deg()}};
}

// Image codecs (libpng, libjpeg) print their own complaints on stderr; the command
// line reports one line per failure, so their output is held back while decoding.
class QuietStderr {
 public:
  QuietStderr() {
    std::fflush(stderr);
    saved_ = ::dup(2);
    int null = ::open("/dev/null", O_WRONLY | O_CLOEXEC);
    if (saved_ >= 0 && null >= 0) ::dup2(null, 2);
    if (null >= 0) ::close(null);
  }
  ~QuietStderr() {
    std::fflush(stderr);
    if (saved_ >= 0) ::dup2(saved_, 2), ::close(saved_);
  }

 private:
  int saved_ = -1;
};

struct ImageRun {
  std::string path, out_dir;
  io::LoadedImage img;
  HostTensor rgb;  // [3, h, w] in [-1, 1]: the image as resized onto the canvas (its region of it)
  diffusion::RunResult run;
  double aspect = 1;  // fy / fx that a square-pixel camera has after the resize (1 in a letterbox, up to rounding)
  bool letterbox = false;
  int64_t canvas_w = 0, canvas_h = 0;
  diffusion::Region region;  // where the image sits on the canvas
};

ImageRun infer(diffusion::Pipeline& pipe, const CalibrateOptions& o, const std::string& path, const std::string& out_dir) {
  ImageRun r;
  r.path = path;
  r.out_dir = out_dir;
  {
    QuietStderr quiet;
    r.img = io::load_image(path, static_cast<uint64_t>(o.max_pixels));
  }
  auto [W, H] = parse_size(o.processing_res, pipe.manifest().processing_res, "--processing-res");
  const auto [canvas, region] = pipe.frame(r.img.rgb, W, H);
  diffusion::RunOptions ro;
  ro.region = region;
  ro.steps = o.steps;
  ro.ensemble = o.ensemble;
  ro.seed = o.seed;
  ro.max_batch = o.batch;
  if (!o.noise.empty()) ro.noise = io::read_npy(o.noise);
  if (!o.quiet)
    std::fprintf(stderr, "%s: %lldx%lld -> %lldx%lld%s, %d members x %d steps\n", path.c_str(),
                 static_cast<long long>(r.img.width), static_cast<long long>(r.img.height), static_cast<long long>(W),
                 static_cast<long long>(H),
                 region.covers(W, H) ? ""
                                     : (" (letterbox: " + std::to_string(region.width) + "x" +
                                        std::to_string(region.height) + " at " + std::to_string(region.x) + "," +
                                        std::to_string(region.y) + ")").c_str(),
                 o.ensemble, o.steps);
  r.run = pipe.run(canvas, ro);
  r.rgb = diffusion::crop_chw(canvas, region);
  r.letterbox = pipe.manifest().letterbox();
  r.canvas_w = W, r.canvas_h = H;
  r.region = region;
  r.aspect = (static_cast<double>(region.height) / r.img.height) / (static_cast<double>(region.width) / r.img.width);
  return r;
}

calib::Solution solve_maps(const CalibrateOptions& o, const std::vector<HostTensor>& maps, double aspect) {
  calib::SolverOptions so = solver_options(o.reference_quirks, aspect);
  return o.solver == "1dof" ? calib::solve_1dof(maps, so) : calib::solve_4dof(maps, so);
}

void write_result(const CalibrateOptions& o, const ImageRun& ir, const calib::Solution& s, bool shared, bool pcd_model) {
  const io::LoadedImage& img = ir.img;
  // spread over the members: each member's map solved alone
  double sx = 0, sxx = 0, sy = 0, syy = 0;
  for (const HostTensor& m : ir.run.member_incident) {
    calib::Intrinsics mk = solve_maps(o, {m}, ir.aspect).k.rescaled(img.width, img.height);
    sx += mk.fx, sxx += mk.fx * mk.fx, sy += mk.fy, syy += mk.fy * mk.fy;
  }
  const double n = static_cast<double>(ir.run.member_incident.size());
  auto stdev = [n](double s1, double s2) { return n > 1 ? std::sqrt(std::max(0.0, s2 / n - (s1 / n) * (s1 / n))) : 0.0; };

  calib::CalibrationResult r;
  r.k = s.k.rescaled(img.width, img.height);
  r.incident = ir.run.incident;
  r.depth = ir.run.depth;
  // the pcd convention's point cloud uses the aligned, median-reduced depth (REFERENCE.md step 7)
  r.points_depth = pcd_model ? ir.run.depth_aligned : ir.run.depth;
  r.processing_k = s.k;
  r.colour = ir.rgb;
  for (float& v : r.colour.data) v = (v + 1.0f) / 2.0f;
  nlohmann::json j = intrinsics_json(r.k);
  j["solver"] = o.solver;
  j["shared"] = shared;
  j["inlier_ratio_x"] = s.inlier_ratio_x;
  j["inlier_ratio_y"] = s.inlier_ratio_y;
  j["processing"] = intrinsics_json(s.k);
  // how the image met the network's canvas: the processing intrinsics are the region's
  j["framing"] = {{"resize", ir.letterbox ? "letterbox" : "squash"},
                  {"canvas", {ir.canvas_w, ir.canvas_h}},
                  {"region", {ir.region.x, ir.region.y, ir.region.width, ir.region.height}}};
  j["ensemble"] = {{"members", o.ensemble}, {"fx_std", stdev(sx, sxx)}, {"fy_std", stdev(sy, syy)}};
  j["steps"] = o.steps;
  j["seed"] = o.noise.empty() ? nlohmann::json(o.seed) : nlohmann::json(nullptr);
  j["reference_quirks"] = o.reference_quirks;
  calib::DepthToPoints dp;
  j["depth_to_points"] = {{"method", "affine: z = near + (far - near) * min-max normalised depth"},
                          {"depth", pcd_model ? "members aligned (scale, shift) and median-reduced" : "depth.npy"},
                          {"near", dp.near},
                          {"far", dp.far}, {"units", "relative"}, {"frame", "processing size, OpenCV camera axes"}};
  j["image"] = {{"path", ir.path}, {"width", img.width}, {"height", img.height}, {"exif_orientation", img.orientation}};
  // the focal the EXIF implies, beside the estimate
  double exif_fx = 0;
  if (img.focal_length_35mm > 0) exif_fx = img.focal_length_35mm / 36.0 * std::max(img.width, img.height);
  else if (img.focal_length_mm > 0 && img.focal_plane_x_res > 0 && img.focal_plane_unit_mm > 0)
    exif_fx = img.focal_length_mm * img.focal_plane_x_res / img.focal_plane_unit_mm;
  if (exif_fx > 0) j["exif_focal_px"] = exif_fx;
  r.intrinsics = j;
  calib::write_outputs(ir.out_dir, r);
  if (o.json) std::cout << j.dump(2) << std::endl;
  else if (!o.quiet)
    std::printf("%s: fx %.2f fy %.2f cx %.2f cy %.2f (%lldx%lld, fov %.1f x %.1f deg) -> %s\n", ir.path.c_str(), r.k.fx,
                r.k.fy, r.k.cx, r.k.cy, static_cast<long long>(r.k.width), static_cast<long long>(r.k.height),
                r.k.fov_x_deg(), r.k.fov_y_deg(), ir.out_dir.c_str());
}

void run_calibrate(const CalibrateOptions& o) {
  check(o.precision == "fp16" || o.precision == "fp32", "--precision must be fp16 or fp32");
  check(o.solver == "4dof" || o.solver == "1dof", "--solver must be 4dof or 1dof");
  check(o.steps >= 1 && o.ensemble >= 1, "--steps and --ensemble must be at least 1");
  check(o.noise.empty() || o.images.size() == 1, "--noise applies to one image");
  for (const auto& img : o.images) check(fs::exists(img), img, ": no such file");
  check(o.max_device_memory_gib >= 0, "--max-device-memory must not be negative");
  RuntimeOptions ro;
  ro.context.device = o.device;
  ro.max_device_memory = static_cast<uint64_t>(o.max_device_memory_gib * (1ull << 30));
  Runtime rt(ro);
  diffusion::Pipeline pipe(rt, o.model.empty() ? default_model() : o.model,
                           o.precision == "fp16" ? DType::f16 : DType::f32);
  auto out_dir = [&](const std::string& img) {
    return o.images.size() == 1 ? o.out : (fs::path(o.out) / fs::path(img).stem()).string();
  };
  if (!o.shared) {
    for (const auto& img : o.images) {
      ImageRun r = infer(pipe, o, img, out_dir(img));
      write_result(o, r, solve_maps(o, {r.run.incident}, r.aspect), false, pipe.manifest().depth_from_noise());
    }
    return;
  }
  // --shared: one camera for all images, solved from all their maps at once
  std::vector<ImageRun> runs;
  std::vector<HostTensor> maps;
  for (const auto& img : o.images) {
    runs.push_back(infer(pipe, o, img, out_dir(img)));
    check(runs.back().img.width == runs[0].img.width && runs.back().img.height == runs[0].img.height, "--shared: ", img,
          " is ", runs.back().img.width, "x", runs.back().img.height, " but ", runs[0].path, " is ", runs[0].img.width,
          "x", runs[0].img.height, " (one camera means one image size)");
    maps.push_back(runs.back().run.incident);
  }
  calib::Solution s = solve_maps(o, maps, runs[0].aspect);
  for (const auto& r : runs) write_result(o, r, s, true, pipe.manifest().depth_from_noise());
}

struct SolveOptions {
  std::string incident, solver = "4dof", image_size;
  bool json = false, reference_quirks = false;
};

void run_solve(const SolveOptions& o) {
  check(o.solver == "4dof" || o.solver == "1dof", "--solver must be 4dof or 1dof");
  HostTensor map;
  const std::string ext = fs::path(o.incident).extension().string();
  if (ext == ".npy") {
    map = io::read_npy(o.incident);
  } else {
    map = io::read_image_data(o.incident);  // EXR: values are rays, not colours
  }
  check(map.shape.size() == 3 && map.shape[2] == 3, o.incident, ": an incident map is [H, W, 3], not ", map.shape);
  const int64_t H = map.shape[0], W = map.shape[1];
  auto [iw, ih] = o.image_size.empty() ? std::pair<int64_t, int64_t>{W, H} : parse_size(o.image_size, 0, "--image-size");
  const double aspect = (static_cast<double>(H) / ih) / (static_cast<double>(W) / iw);
  calib::SolverOptions so = solver_options(o.reference_quirks, aspect);
  calib::Solution s = o.solver == "1dof" ? calib::solve_1dof(map, so) : calib::solve_4dof(map, so);
  calib::Intrinsics k = s.k.rescaled(iw, ih);
  nlohmann::json j = intrinsics_json(k);
  j["solver"] = o.solver;
  j["inlier_ratio_x"] = s.inlier_ratio_x;
  j["inlier_ratio_y"] = s.inlier_ratio_y;
  j["processing"] = intrinsics_json(s.k);
  if (o.json) std::cout << j.dump(2) << std::endl;
  else std::printf("fx %.3f fy %.3f cx %.3f cy %.3f (%lldx%lld)\n", k.fx, k.fy, k.cx, k.cy,
                   static_cast<long long>(k.width), static_cast<long long>(k.height));
}

}  // namespace

void add_calibrate_command(CLI::App& app) {
  auto o = std::make_shared<CalibrateOptions>();
  CLI::App* c = app.add_subcommand("calibrate", "estimate intrinsics, incident map and depth of photos");
  c->add_option("IMAGE", o->images, "input images")->required();
  c->add_option("--model", o->model, "DiffCalib model folder (default: the shipped model)");
  c->add_option("--out", o->out, "output folder (several images: one subfolder per image)");
  c->add_option("--steps", o->steps, "DDIM steps (10)");
  c->add_option("--ensemble", o->ensemble, "ensemble members (10)");
  c->add_option("--seed", o->seed, "seed of the initial noise (42)");
  c->add_option("--noise", o->noise, "float32 [E, C, h, w] initial latents instead of the generator");
  c->add_option("--processing-res", o->processing_res, "N or WxH (default: the model's diffcalib.json)");
  c->add_option("--precision", o->precision, "fp16 | fp32 (fp32)");
  c->add_option("--solver", o->solver, "4dof | 1dof (4dof)");
  c->add_option("--device", o->device, "Vulkan device index or name substring");
  c->add_option("--batch", o->batch, "ensemble members per U-Net batch (default: all)");
  c->add_option("--max-pixels", o->max_pixels, "refuse larger images before decoding (100e6)");
  c->add_option("--max-device-memory", o->max_device_memory_gib,
                "GiB of device memory to use at most (default: the device heap; 3/4 of RAM on CPU devices)");
  c->add_flag("--reference-quirks", o->reference_quirks, "reproduce the reference solver (8-bit map, 4/3, no refinement)");
  c->add_flag("--shared", o->shared, "one camera for all images: pool their incident maps into one solve");
  c->add_flag("--json", o->json, "print intrinsics.json on stdout");
  c->add_flag("--quiet", o->quiet, "no progress on stderr");
  c->callback([o] { run_calibrate(*o); });

  auto s = std::make_shared<SolveOptions>();
  CLI::App* v = app.add_subcommand("solve", "intrinsics from an incident map [H, W, 3] (.npy)");
  v->add_option("INCIDENT", s->incident, "incident map")->required();
  v->add_option("--solver", s->solver, "4dof | 1dof");
  v->add_option("--image-size", s->image_size, "WxH to rescale the result to");
  v->add_flag("--reference-quirks", s->reference_quirks, "reproduce the reference solver");
  v->add_flag("--json", s->json, "print JSON");
  v->callback([s] { run_solve(*s); });
}

}  // namespace diffcalib::app
