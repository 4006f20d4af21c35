// `diffcalib calibrate IMAGE...` (the main job) and `diffcalib solve INCIDENT`.
#include <fcntl.h>
#include <unistd.h>

#include <chrono>
#include <condition_variable>
#include <csignal>
#include <deque>
#include <future>
#include <mutex>
#include <optional>
#include <thread>
#include <cstdio>
#include <filesystem>
#include <map>
#include <iostream>
#include <tuple>

#include "apps/commands.h"
#include "apps/options.h"
#include "calib/calibrator.h"
#include "calib/collection.h"
#include "calib/outputs.h"
#include "calib/solver.h"
#include "engine/diffusion/pipeline.h"
#include "engine/error.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"
#include "engine/util/sha256.h"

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
  std::vector<std::string> lists;  // --list FILE (one path a line, "-": stdin)
  std::string shard, summary;
  bool resume = false;
};

// Held by whatever writes to stderr: the loader thread's decodes silence it meanwhile.
std::mutex& stderr_mutex() {
  static std::mutex m;
  return m;
}

// Image codecs (libpng, libjpeg) print their own complaints on stderr; the command
// line reports one line per failure, so their output is held back while decoding
// (and the other threads' lines wait).
class QuietStderr {
 public:
  QuietStderr() : lock_(stderr_mutex()) {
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
  std::lock_guard<std::mutex> lock_;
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
      std::unique_lock<std::mutex> lock(stderr_mutex(), std::try_to_lock);  // no wait on a decode
      if (tty_ && lock.owns_lock()) {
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
  std::lock_guard<std::mutex> lock(stderr_mutex());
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
  const nlohmann::json written = c.write(out_dir);
  for (const std::string& w : c.warnings) warn(c.source, w);
  if (o.json) {
    std::cout << written.dump(2) << std::endl;
  } else if (!o.quiet) {
    const calib::Intrinsics& k = c.k;
    std::printf("%s: fx %.2f fy %.2f cx %.2f cy %.2f (%lldx%lld, fov %.1f x %.1f deg) -> %s\n", c.source.c_str(), k.fx,
                k.fy, k.cx, k.cy, static_cast<long long>(k.width), static_cast<long long>(k.height), k.fov_x_deg(),
                k.fov_y_deg(), out_dir.c_str());
  }
}

// An image of the run, as the loader thread leaves it for the device and the writer.
struct Prepared {
  const calib::CollectionImage* image = nullptr;
  std::string folder, fingerprint;
  enum class What { run, skip, fail } what = What::run;
  io::LoadedImage pixels;
  nlohmann::json done;      // skip: the complete result's intrinsics.json
  std::string error;        // fail: why the image could not be read
  double decode_s = 0;
};

// A finished inference on its way to the solver and the files, or an image that
// needs no device work (skipped, unreadable).
struct Finished {
  Prepared prepared;
  std::optional<calib::Inference> inference;
  double infer_s = 0;
};

double seconds_since(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count();
}

double unix_time() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

// The writer: solves each inference, writes its folder and its summary line, and
// reports it, in the run's order, while the device works on the next image.
class Writer {
 public:
  Writer(const CalibrateOptions& o, const calib::Calibrator& cal, const calib::Shard& shard, calib::SummaryLog* summary)
      : o_(o), cal_(cal), shard_(shard), summary_(summary), thread_([this] { loop(); }) {}
  ~Writer() { finish(); }

  // Waits while one job is already queued: memory holds at most the image being
  // decoded, the one on the device, one queued and one being written.
  void push(Finished job) {
    std::unique_lock<std::mutex> lock(mutex_);
    room_.wait(lock, [&] { return queue_.empty() || error_; });
    queue_.push_back(std::move(job));
    ready_.notify_one();
  }
  // Ends the thread after the queued jobs; rethrows a failure that ends the run.
  void finish() {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      closed_ = true;
      ready_.notify_one();
    }
    if (thread_.joinable()) thread_.join();
  }
  void rethrow() {
    if (error_) std::rethrow_exception(error_);
  }
  bool failed() const { return failed_run_.load(); }
  int64_t done = 0, skipped = 0, failed_images = 0;

 private:
  void loop() {
    for (;;) {
      Finished job;
      {
        std::unique_lock<std::mutex> lock(mutex_);
        ready_.wait(lock, [&] { return !queue_.empty() || closed_; });
        if (queue_.empty()) return;
        job = std::move(queue_.front());
        queue_.pop_front();
        room_.notify_one();
      }
      if (error_) continue;  // the run is ending: nothing more is written
      try {
        write(std::move(job));
      } catch (...) {
        std::lock_guard<std::mutex> lock(mutex_);
        error_ = std::current_exception();
        failed_run_ = true;
        room_.notify_one();
      }
    }
  }

  nlohmann::json line(const Prepared& p, const char* status) const {
    nlohmann::json j = {{"time", unix_time()}, {"image", p.image->path}, {"output", p.folder}, {"status", status}};
    if (shard_.count > 1) j["shard"] = shard_.text();
    if (!p.fingerprint.empty()) j["fingerprint"] = p.fingerprint;
    return j;
  }

  // A summary line's camera: fx fy cx cy width height of an intrinsics.json object.
  static void camera_fields(const nlohmann::json& camera, nlohmann::json& j) {
    for (const char* k : {"fx", "fy", "cx", "cy", "width", "height"}) j[k] = camera.value(k, nlohmann::json());
  }

  void failed(const Prepared& p, const std::string& why, double seconds) {
    ++failed_images;
    if (summary_) {
      nlohmann::json j = line(p, "failed");
      j["error"] = why;
      j["seconds"] = {{"total", seconds}};
      summary_->append(j);
    }
    std::lock_guard<std::mutex> lock(stderr_mutex());
    std::fprintf(stderr, "%s: skipped: %s\n", p.image->path.c_str(), why.c_str());
  }

  void write(Finished job) {
    const Prepared& p = job.prepared;
    if (p.what == Prepared::What::skip) {
      ++skipped;
      if (summary_) {
        nlohmann::json j = line(p, "skipped");
        camera_fields(p.done, j);
        summary_->append(j);
      }
      if (!o_.quiet) {
        std::lock_guard<std::mutex> lock(stderr_mutex());
        std::fprintf(stderr, "%s: complete in %s, skipped (--resume)\n", p.image->path.c_str(), p.folder.c_str());
      }
      return;
    }
    if (p.what == Prepared::What::fail) {
      failed(p, p.error, p.decode_s);
      return;
    }
    const auto t0 = std::chrono::steady_clock::now();
    try {
      calib::Calibration c = cal_.solve(std::move(*job.inference));
      c.fingerprint = p.fingerprint;
      const double solve_s = seconds_since(t0);
      const auto t1 = std::chrono::steady_clock::now();
      report(o_, c, p.folder);
      const double write_s = seconds_since(t1);
      ++done;
      if (summary_) {
        nlohmann::json j = line(p, "ok");
        camera_fields(calib::camera_json(c.k), j);
        j["seconds"] = {{"decode", p.decode_s}, {"infer", job.infer_s}, {"solve", solve_s}, {"write", write_s},
                        {"total", p.decode_s + job.infer_s + solve_s + write_s}};
        summary_->append(j);
      }
    } catch (const std::exception& e) {  // also a filesystem error while writing the outputs
      if (!o_.keep_going) throw;
      failed(p, error_line(e), p.decode_s + job.infer_s + seconds_since(t0));
    }
  }

  const CalibrateOptions& o_;
  const calib::Calibrator& cal_;
  const calib::Shard& shard_;
  calib::SummaryLog* summary_;
  std::mutex mutex_;
  std::condition_variable ready_, room_;
  std::deque<Finished> queue_;
  bool closed_ = false;
  std::exception_ptr error_;
  std::atomic<bool> failed_run_{false};
  std::thread thread_;  // last: starts once the rest is made
};

void run_calibrate(const CalibrateOptions& o) {
  check(o.precision == "fp16" || o.precision == "fp32", "--precision must be fp16 or fp32");
  check(o.solver == "4dof" || o.solver == "1dof", "--solver must be 4dof or 1dof");
  check(!o.images.empty() || !o.lists.empty(), "give the images to calibrate: files, folders or --list FILE");
  check(!(o.keep_going && o.shared), "--keep-going does not apply to --shared (one solve needs every image)");
  check(!(o.shared && (o.resume || !o.shard.empty())),
        "--resume and --shard do not apply to --shared (one solve needs every image at once)");
  const calib::Shard shard = o.shard.empty() ? calib::Shard{} : calib::Shard::parse(o.shard);
  const std::vector<calib::CollectionImage> all = calib::gather_images(o.images, o.lists, o.out);
  std::vector<const calib::CollectionImage*> images;
  for (const calib::CollectionImage& img : all)
    if (shard.holds(img.key)) images.push_back(&img);
  check(o.noise.empty() || all.size() == 1, "--noise applies to one image");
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
  co.accept_damaged = o.accept_damaged;
  std::tie(co.processing_width, co.processing_height) =
      parse_size(o.processing_res, cal.pipeline().manifest().processing_res, "--processing-res");
  cal.check_options(co);  // before anything runs
  if (!o.noise.empty()) co.noise = io::read_npy(o.noise);
  std::optional<calib::SummaryLog> summary;
  if (!o.summary.empty()) summary.emplace(o.summary);
  if (images.empty()) {
    if (!o.quiet) std::fprintf(stderr, "shard %s: none of the %zu images falls to this shard\n", shard.text().c_str(), all.size());
    return;
  }
  StopOnSignal stop_on_signal;
  ProgressLine progress_line(o.quiet);
  const diffusion::ProgressFn progress = progress_line.callback();
  auto describe = [&](const std::string& path, const io::LoadedImage& img) {
    if (o.quiet) return;
    const int64_t W = co.processing_width, H = co.processing_height;
    const diffusion::Region g = diffusion::fit_region(img.width, img.height, W, H, cal.pipeline().manifest().letterbox());
    std::lock_guard<std::mutex> lock(stderr_mutex());
    std::fprintf(stderr, "%s: %lldx%lld -> %lldx%lld%s, %d members x %d steps\n", path.c_str(),
                 static_cast<long long>(img.width), static_cast<long long>(img.height), static_cast<long long>(W),
                 static_cast<long long>(H),
                 g.covers(W, H) ? ""
                                : (" (letterbox: " + std::to_string(g.width) + "x" + std::to_string(g.height) + " at " +
                                   std::to_string(g.x) + "," + std::to_string(g.y) + ")").c_str(),
                 o.ensemble, o.steps);
  };
  if (o.shared) {  // one camera for all images, solved from all their maps at once
    std::vector<calib::Inference> runs;
    for (const calib::CollectionImage* img : images) {
      const io::LoadedImage pixels = load_quietly(img->path, o.max_pixels, o.accept_damaged);
      describe(img->path, pixels);
      runs.push_back(cal.infer(pixels, co, progress));
      runs.back().source = img->path;
      const calib::ImageInfo &a = runs.back().image, &first = runs[0].image;
      check(a.width == first.width && a.height == first.height, "--shared: ", img->path, " is ", a.width, "x", a.height,
            " but ", runs[0].source, " is ", first.width, "x", first.height,
            " (one camera means one image size)");  // before the next runs
    }
    std::map<std::string, std::string> folder;
    for (const calib::CollectionImage* img : images) folder[img->path] = img->folder(o.out);
    for (const calib::Calibration& c : cal.solve_shared(std::move(runs))) report(o, c, folder[c.source]);
    return;
  }
  // Each image: read (and, with --resume, checked against its folder) on a loader
  // thread, run on the device here, solved and written on the writer thread, so that
  // the device is not idle while files are decoded or written.
  auto prepare = [&](const calib::CollectionImage* img) {
    Prepared p;
    p.image = img;
    p.folder = img->folder(o.out);
    const auto t0 = std::chrono::steady_clock::now();
    try {
      check(fs::is_regular_file(img->path), img->path, ": not a file");
      p.fingerprint = cal.fingerprint(co, util::sha256_of_file(img->path));
      if (o.resume && calib::result_complete(p.folder, p.fingerprint, &p.done)) {
        p.what = Prepared::What::skip;
        calib::remove_abandoned_stages(p.folder);  // a run killed after its last rename
        return p;
      }
      p.pixels = load_quietly(img->path, o.max_pixels, o.accept_damaged);
    } catch (const std::exception& e) {
      p.what = Prepared::What::fail;
      p.error = error_line(e);
    }
    p.decode_s = seconds_since(t0);
    return p;
  };
  Writer writer(o, cal, shard, summary ? &*summary : nullptr);
  const diffusion::ProgressFn guarded = [&](const diffusion::Progress& p) { return progress(p) && !writer.failed(); };
  std::future<Prepared> next = std::async(std::launch::async, prepare, images[0]);
  try {
    for (size_t i = 0; i < images.size() && !writer.failed(); ++i) {
      Finished job;
      job.prepared = next.get();
      if (i + 1 < images.size()) next = std::async(std::launch::async, prepare, images[i + 1]);
      if (job.prepared.what == Prepared::What::fail && !o.keep_going) fail(job.prepared.error);
      if (job.prepared.what == Prepared::What::run) {
        describe(images[i]->path, job.prepared.pixels);
        const auto t0 = std::chrono::steady_clock::now();
        try {
          job.inference = cal.infer(job.prepared.pixels, co, guarded);
          job.inference->source = images[i]->path;
        } catch (const Cancelled&) {
          throw;
        } catch (const std::exception& e) {
          if (!o.keep_going) throw;
          job.prepared.what = Prepared::What::fail;
          job.prepared.error = error_line(e);
        }
        job.infer_s = seconds_since(t0);
        job.prepared.pixels = {};
      }
      writer.push(std::move(job));
    }
  } catch (...) {
    if (next.valid()) next.wait();
    writer.finish();
    if (!writer.failed()) throw;  // a stop on request or a device error: the queued results were written
  }
  if (next.valid()) next.wait();
  writer.finish();
  writer.rethrow();
  const int64_t n = static_cast<int64_t>(images.size());
  if (!o.quiet && n > 1)
    std::fprintf(stderr, "%lld images%s: %lld calibrated, %lld complete already, %lld failed\n",
                 static_cast<long long>(n), shard.count > 1 ? (" in shard " + shard.text()).c_str() : "",
                 static_cast<long long>(writer.done), static_cast<long long>(writer.skipped),
                 static_cast<long long>(writer.failed_images));
  check(writer.failed_images == 0, writer.failed_images, " of ", n,
        " images failed (--keep-going; each is named above)");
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
  c->add_option("IMAGE", o->images, "input images, and folders of them (searched recursively)");
  c->add_option("--list", o->lists, "a file of image paths, one a line ('-': stdin)");
  c->add_flag("--resume", o->resume, "skip images whose folder holds a complete result of this model and these options");
  c->add_option("--shard", o->shard, "K/N: take only shard K (0..N-1) of N, split by path");
  c->add_option("--summary", o->summary, "append one JSON line per image to this file (.jsonl)");
  c->add_option("--model", o->model, "DiffCalib model folder (default: the shipped model)");
  c->add_option("--out", o->out, "output folder (several images or a folder: one subfolder per image, by its path)");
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
