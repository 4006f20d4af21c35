// `diffcalib calibrate IMAGE...` (the main job) and `diffcalib solve INCIDENT`.
#include <fcntl.h>
#include <unistd.h>

#include <csignal>
#include <cstdio>
#include <filesystem>
#include <map>
#include <iostream>
#include <tuple>

#include "apps/commands.h"
#include "apps/options.h"
#include "calib/calibrator.h"
#include "calib/solver.h"
#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"

namespace diffcalib::app {

namespace fs = std::filesystem;

std::string default_model() { return calib::default_model_folder(); }

namespace {

struct CalibrateOptions {
  std::vector<std::string> images;
  std::string model, out = "diffcalib-out", noise, processing_res, precision = "fp32", solver = "4dof", device;
  int steps = 10, ensemble = 10, batch = 0;
  uint64_t seed = 42;
  double max_pixels = 100e6;
  double max_device_memory_gib = 0;
  bool json = false, quiet = false, reference_quirks = false, shared = false, keep_going = false;
  bool accept_damaged = false;
};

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

// Ctrl-C (SIGINT) or SIGTERM during a run: the run stops at its next progress report
// (after the current U-Net call or decode) and ends as an error, leaving no
// partial result; a second signal ends the process at once.
volatile std::sig_atomic_t g_stop = 0;

extern "C" void on_stop_signal(int sig) {
  g_stop = 1;
  std::signal(sig, SIG_DFL);
}

// A signal the process was started ignoring (nohup, a background job) stays ignored.
class StopOnSignal {
 public:
  StopOnSignal() : int_(catch_signal(SIGINT)), term_(catch_signal(SIGTERM)) {}
  ~StopOnSignal() {
    std::signal(SIGINT, int_);
    std::signal(SIGTERM, term_);
  }

 private:
  static void (*catch_signal(int sig))(int) {
    void (*before)(int) = std::signal(sig, on_stop_signal);
    if (before == SIG_IGN) std::signal(sig, SIG_IGN);
    return before;
  }
  void (*int_)(int);
  void (*term_)(int);
};

// What the run is doing, on one rewritten line when stderr is a terminal; the line
// is wiped when the image's decode ends, or when the command ends early (an error
// message then starts on a clean line).
class ProgressLine {
 public:
  explicit ProgressLine(bool quiet) : tty_(!quiet && ::isatty(2)) {}
  ~ProgressLine() { wipe(); }
  ProgressLine(const ProgressLine&) = delete;
  ProgressLine& operator=(const ProgressLine&) = delete;

  diffusion::ProgressFn callback() {
    return [this](const diffusion::Progress& p) {
      if (tty_) {
        std::fprintf(stderr, "\r  %s %lld/%lld   ", diffusion::stage_name(p.stage), static_cast<long long>(p.done),
                     static_cast<long long>(p.total));
        open_ = true;
        if (p.stage == diffusion::Progress::Stage::decode && p.done == p.total) wipe();
        std::fflush(stderr);
      }
      return g_stop == 0;
    };
  }

 private:
  void wipe() {
    if (open_) std::fprintf(stderr, "\r%40s\r", ""), std::fflush(stderr);
    open_ = false;
  }
  bool tty_, open_ = false;
};

// One line on stderr that does not change the exit status.
void warn(const std::string& source, const std::string& what) {
  std::fprintf(stderr, "%s: warning: %s\n", source.c_str(), what.c_str());
}

io::LoadedImage load_quietly(const std::string& path, double max_pixels, bool accept_damaged) {
  io::LoadedImage img;
  {
    QuietStderr quiet;
    img = io::load_image(path, static_cast<uint64_t>(max_pixels), accept_damaged);
  }
  if (!img.damage.empty()) warn(path, "damaged image read as far as it goes (" + img.damage + ")");
  return img;
}

void report(const CalibrateOptions& o, const calib::Calibration& c, const std::string& out_dir) {
  c.write(out_dir);
  for (const std::string& w : c.warnings) warn(c.source, w);
  if (o.json) {
    std::cout << c.intrinsics_json().dump(2) << std::endl;
  } else if (!o.quiet) {
    const calib::Intrinsics& k = c.k;
    std::printf("%s: fx %.2f fy %.2f cx %.2f cy %.2f (%lldx%lld, fov %.1f x %.1f deg) -> %s\n", c.source.c_str(), k.fx,
                k.fy, k.cx, k.cy, static_cast<long long>(k.width), static_cast<long long>(k.height), k.fov_x_deg(),
                k.fov_y_deg(), out_dir.c_str());
  }
}

// Where an image's files go: --out itself for one image, else a folder per image.
std::string image_folder(const CalibrateOptions& o, const std::string& img) {
  return o.images.size() == 1 ? o.out : (fs::path(o.out) / fs::path(img).stem()).string();
}

void run_calibrate(const CalibrateOptions& o) {
  check(o.precision == "fp16" || o.precision == "fp32", "--precision must be fp16 or fp32");
  check(o.solver == "4dof" || o.solver == "1dof", "--solver must be 4dof or 1dof");
  check(o.noise.empty() || o.images.size() == 1, "--noise applies to one image");
  check(!(o.keep_going && o.shared), "--keep-going does not apply to --shared (one solve needs every image)");
  for (const auto& img : o.images) check(fs::exists(img), img, ": no such file");
  // one folder an image: two that would share one are refused before any work
  if (o.images.size() > 1) {
    std::map<std::string, std::string> folder_of;
    for (const auto& img : o.images) {
      const std::string folder = image_folder(o, img);
      auto [it, fresh] = folder_of.emplace(folder, img);
      check(fresh, it->second, " and ", img, " would both write ", folder,
            " (one folder per file name): give them different names or separate runs");
    }
  }
  calib::CalibratorOptions opts;
  opts.model = o.model;
  opts.precision = o.precision == "fp16" ? DType::f16 : DType::f32;
  opts.device = o.device;
  opts.max_device_memory = static_cast<uint64_t>(o.max_device_memory_gib * (1ull << 30));
  calib::Calibrator cal(opts);
  calib::CalibrateOptions co;
  co.steps = o.steps;
  co.ensemble = o.ensemble;
  co.seed = o.seed;
  co.max_batch = o.batch;
  co.solver = o.solver == "1dof" ? calib::SolverKind::one_dof : calib::SolverKind::four_dof;
  co.reference_quirks = o.reference_quirks;
  std::tie(co.processing_width, co.processing_height) =
      parse_size(o.processing_res, cal.pipeline().manifest().processing_res, "--processing-res");
  cal.check_options(co);  // before anything runs
  if (!o.noise.empty()) co.noise = io::read_npy(o.noise);
  StopOnSignal stop_on_signal;
  ProgressLine progress_line(o.quiet);
  const diffusion::ProgressFn progress = progress_line.callback();
  auto out_dir = [&](const std::string& img) { return image_folder(o, img); };
  // the image's sizes, its region of the canvas and the work, before it runs
  auto infer = [&](const std::string& path) {
    const io::LoadedImage img = load_quietly(path, o.max_pixels, o.accept_damaged);
    if (!o.quiet) {
      const int64_t W = co.processing_width, H = co.processing_height;
      const diffusion::Region g = diffusion::fit_region(img.width, img.height, W, H, cal.pipeline().manifest().letterbox());
      std::fprintf(stderr, "%s: %lldx%lld -> %lldx%lld%s, %d members x %d steps\n", path.c_str(),
                   static_cast<long long>(img.width), static_cast<long long>(img.height), static_cast<long long>(W),
                   static_cast<long long>(H),
                   g.covers(W, H) ? ""
                                  : (" (letterbox: " + std::to_string(g.width) + "x" + std::to_string(g.height) +
                                     " at " + std::to_string(g.x) + "," + std::to_string(g.y) + ")").c_str(),
                   o.ensemble, o.steps);
    }
    calib::Inference r = cal.infer(img, co, progress);
    r.source = path;
    return r;
  };
  if (!o.shared) {
    // --keep-going: an image that fails is reported and skipped (its folder gets no
    // intrinsics.json); the command still fails at the end, naming how many did.
    // A stop on request (Cancelled) ends the whole run.
    size_t failed = 0;
    for (const auto& path : o.images) {
      try {
        report(o, cal.solve(infer(path)), out_dir(path));
      } catch (const Cancelled&) {
        throw;
      } catch (const std::exception& e) {  // also a filesystem error while writing the outputs
        if (!o.keep_going) throw;
        ++failed;
        std::fprintf(stderr, "%s: skipped: %s\n", path.c_str(), error_line(e).c_str());
      }
    }
    check(failed == 0, failed, " of ", o.images.size(), " images failed (--keep-going; each is named above)");
    return;
  }
  // --shared: one camera for all images, solved from all their maps at once
  std::vector<calib::Inference> runs;
  for (const auto& path : o.images) {
    runs.push_back(infer(path));
    const calib::ImageInfo &a = runs.back().image, &first = runs[0].image;
    check(a.width == first.width && a.height == first.height, "--shared: ", path, " is ", a.width, "x", a.height, " but ",
          runs[0].source, " is ", first.width, "x", first.height, " (one camera means one image size)");  // before the next runs
  }
  for (const calib::Calibration& c : cal.solve_shared(std::move(runs))) report(o, c, out_dir(c.source));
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
  calib::SolverOptions so = calib::solver_options(o.reference_quirks, aspect);
  calib::Solution s = o.solver == "1dof" ? calib::solve_1dof(map, so) : calib::solve_4dof(map, so);
  calib::Intrinsics k = s.k.rescaled(iw, ih);
  const std::string impossible = calib::impossible_camera(k);
  check(impossible.empty(), o.incident, ": no camera: ", impossible,
        "; the map does not describe a pinhole camera (a channel flipped or out of order?)");
  nlohmann::json j = calib::camera_json(k);
  const std::vector<std::string> warnings = calib::camera_warnings(k);
  for (const std::string& w : warnings) warn(o.incident, w);
  if (!warnings.empty()) j["warnings"] = warnings;
  j["solver"] = o.solver;
  j["inlier_ratio_x"] = s.inlier_ratio_x;
  j["inlier_ratio_y"] = s.inlier_ratio_y;
  j["processing"] = calib::camera_json(s.k);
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
  c->add_option("--steps", o->steps, "DDIM steps (10)")->check(integer_in(1, 1000));
  c->add_option("--ensemble", o->ensemble, "ensemble members (10)")->check(integer_in(1, 1000));
  c->add_option("--seed", o->seed, "seed of the initial noise (42)")->check(whole_number(UINT64_MAX));
  c->add_option("--noise", o->noise, "float32 [E, C, h, w] initial latents instead of the generator");
  c->add_option("--processing-res", o->processing_res, "N or WxH (default: the model's diffcalib.json)");
  c->add_option("--precision", o->precision, "fp16 | fp32 (fp32)");
  c->add_option("--solver", o->solver, "4dof | 1dof (4dof)");
  c->add_option("--device", o->device, "Vulkan device index or name substring");
  c->add_option("--batch", o->batch, "ensemble members per U-Net batch (default: all)")->check(integer_in(0, 1000));
  c->add_option("--max-pixels", o->max_pixels, "refuse larger images before decoding (100e6)")
      ->check(finite_in(1, 1e12));
  c->add_option("--max-device-memory", o->max_device_memory_gib,
                "GiB of device memory to use at most (default: the device heap; 3/4 of RAM on CPU devices)")
      ->check(finite_in(0, 1e6));
  c->add_flag("--reference-quirks", o->reference_quirks, "reproduce the reference solver (8-bit map, 4/3, no refinement)");
  c->add_flag("--shared", o->shared, "one camera for all images: pool their incident maps into one solve");
  c->add_flag("--accept-damaged", o->accept_damaged,
              "read what can be read of a damaged or truncated image, with a warning (default: refuse it)");
  c->add_flag("--keep-going", o->keep_going, "several images: skip one that fails, report it, and go on (exit 1 at the end)");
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
