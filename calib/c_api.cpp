#include "calib/c_api.h"

#include <cstdio>
#include <exception>
#include <memory>
#include <optional>
#include <string>

#include "calib/calibrator.h"
#include "engine/error.h"

struct diffcalib_calibrator {
  std::unique_ptr<diffcalib::calib::Calibrator> cal;
  std::optional<diffcalib::calib::Calibration> last;
};

namespace {

using namespace diffcalib;

void set_error(char* err, size_t size, const char* what) {
  if (err && size > 0) std::snprintf(err, size, "%s", what);
}

// Runs f, turning every exception into a status and one line in err.
template <typename F>
int guarded(char* err, size_t size, F&& f) {
  set_error(err, size, "");
  try {
    f();
    return DIFFCALIB_OK;
  } catch (const Cancelled& e) {
    set_error(err, size, e.what());
    return DIFFCALIB_CANCELLED;
  } catch (const std::exception& e) {
    set_error(err, size, e.what());
  } catch (...) {
    set_error(err, size, "unknown error");
  }
  return DIFFCALIB_ERROR;
}

calib::CalibrateOptions run_options(const diffcalib_run_options* o) {
  diffcalib_run_options d;
  diffcalib_run_options_default(&d);
  if (!o) o = &d;
  calib::CalibrateOptions c;
  c.steps = o->steps;
  c.ensemble = o->ensemble;
  c.seed = o->seed;
  c.solver = o->one_dof ? calib::SolverKind::one_dof : calib::SolverKind::four_dof;
  c.processing_width = o->processing_width;
  c.processing_height = o->processing_height;
  return c;
}

diffusion::ProgressFn progress_of(diffcalib_progress_fn fn, void* user) {
  if (!fn) return {};
  return [fn, user](const diffusion::Progress& p) { return fn(static_cast<int>(p.stage), p.done, p.total, user) != 0; };
}

// The stages' numbers in the C header are the enum's order.
static_assert(static_cast<int>(diffusion::Progress::Stage::encode) == DIFFCALIB_STAGE_ENCODE &&
              static_cast<int>(diffusion::Progress::Stage::denoise) == DIFFCALIB_STAGE_DENOISE &&
              static_cast<int>(diffusion::Progress::Stage::decode) == DIFFCALIB_STAGE_DECODE);

void finish(diffcalib_calibrator* h, calib::Calibration c, const diffcalib_run_options* o, diffcalib_result* r) {
  if (o && o->out_dir) c.write(o->out_dir);
  if (r) {
    *r = diffcalib_result{};
    r->fx = c.k.fx, r->fy = c.k.fy, r->cx = c.k.cx, r->cy = c.k.cy;
    r->width = c.k.width, r->height = c.k.height;
    r->fx_std = c.fx_std, r->fy_std = c.fy_std;
    r->inlier_ratio_x = c.solution.inlier_ratio_x, r->inlier_ratio_y = c.solution.inlier_ratio_y;
    r->map_height = c.run.incident.shape[0], r->map_width = c.run.incident.shape[1];
  }
  h->last = std::move(c);
}

}  // namespace

extern "C" {

const char* diffcalib_version(void) { return DIFFCALIB_VERSION; }

void diffcalib_run_options_default(diffcalib_run_options* o) {
  if (!o) return;
  const calib::CalibrateOptions d;
  *o = diffcalib_run_options{};
  o->steps = d.steps;
  o->ensemble = d.ensemble;
  o->seed = d.seed;
}

diffcalib_calibrator* diffcalib_open(const diffcalib_open_options* o, char* err, size_t err_size) {
  auto h = std::make_unique<diffcalib_calibrator>();
  const int status = guarded(err, err_size, [&] {
    calib::CalibratorOptions c;
    if (o) {
      check(o->max_device_memory_gib >= 0, "max_device_memory_gib must not be negative");
      c.model = o->model ? o->model : "";
      c.precision = o->fp16 ? DType::f16 : DType::f32;
      c.device = o->device ? o->device : "";
      c.max_device_memory = static_cast<uint64_t>(o->max_device_memory_gib * (1ull << 30));
    }
    h->cal = std::make_unique<calib::Calibrator>(c);
  });
  return status == DIFFCALIB_OK ? h.release() : nullptr;
}

void diffcalib_close(diffcalib_calibrator* cal) { delete cal; }

int diffcalib_calibrate_file(diffcalib_calibrator* cal, const char* path, const diffcalib_run_options* o,
                             diffcalib_progress_fn progress, void* user, diffcalib_result* result, char* err,
                             size_t err_size) {
  return guarded(err, err_size, [&] {
    check(cal != nullptr && path != nullptr, "diffcalib_calibrate_file: no calibrator or no path");
    finish(cal, cal->cal->calibrate_file(path, run_options(o), progress_of(progress, user)), o, result);
  });
}

int diffcalib_calibrate_rgb(diffcalib_calibrator* cal, const float* rgb, int64_t width, int64_t height,
                            const diffcalib_run_options* o, diffcalib_progress_fn progress, void* user,
                            diffcalib_result* result, char* err, size_t err_size) {
  return guarded(err, err_size, [&] {
    check(cal != nullptr && rgb != nullptr, "diffcalib_calibrate_rgb: no calibrator or no pixels");
    check(width > 0 && height > 0 && width * height <= 1'000'000'000, "diffcalib_calibrate_rgb: image size ", width,
          "x", height, " is not usable");
    io::LoadedImage img;
    img.width = width, img.height = height;
    img.rgb = HostTensor({3, height, width});
    const int64_t plane = width * height;
    for (int64_t p = 0; p < plane; ++p)
      for (int64_t c = 0; c < 3; ++c) img.rgb.data[static_cast<size_t>(c * plane + p)] = rgb[p * 3 + c];
    finish(cal, cal->cal->calibrate(img, run_options(o), progress_of(progress, user)), o, result);
  });
}

int diffcalib_last_maps(const diffcalib_calibrator* cal, float* incident, size_t incident_count, float* depth,
                        size_t depth_count, char* err, size_t err_size) {
  return guarded(err, err_size, [&] {
    check(cal != nullptr && cal->last.has_value(), "diffcalib_last_maps: no calibration has succeeded on this handle");
    const HostTensor &inc = cal->last->run.incident, &dep = cal->last->run.depth;
    if (incident) {
      check(incident_count >= inc.data.size(), "diffcalib_last_maps: the incident buffer holds ", incident_count,
            " floats, the map has ", inc.data.size());
      std::copy(inc.data.begin(), inc.data.end(), incident);
    }
    if (depth) {
      check(depth_count >= dep.data.size(), "diffcalib_last_maps: the depth buffer holds ", depth_count,
            " floats, the map has ", dep.data.size());
      std::copy(dep.data.begin(), dep.data.end(), depth);
    }
  });
}

}  // extern "C"
