/* diffcalib from C, and from anything with a C FFI (Python ctypes, Rust, C#): the
 * calib::Calibrator of calib/calibrator.h behind an opaque handle. Calls that can
 * fail return a status and, when err is given, write one line (NUL-terminated,
 * cut to err_size) saying what was wrong. No C++ exception leaves these calls.
 * A handle is used by one thread at a time; separate handles may run at once.
 *
 *   diffcalib_open_options oo = {0};            // the shipped model, fp32
 *   char err[256];
 *   diffcalib_calibrator* cal = diffcalib_open(&oo, err, sizeof err);
 *   diffcalib_run_options ro;
 *   diffcalib_run_options_default(&ro);         // 10 steps, 10 members, seed 42, 4-DoF
 *   diffcalib_result r;
 *   if (diffcalib_calibrate_file(cal, "photo.jpg", &ro, NULL, NULL, &r, err, sizeof err) == DIFFCALIB_OK)
 *     printf("fx %f fy %f cx %f cy %f\n", r.fx, r.fy, r.cx, r.cy);
 *   diffcalib_close(cal);
 */
#ifndef DIFFCALIB_C_API_H
#define DIFFCALIB_C_API_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

enum { DIFFCALIB_OK = 0, DIFFCALIB_ERROR = 1, DIFFCALIB_CANCELLED = 2 };
enum { DIFFCALIB_STAGE_ENCODE = 0, DIFFCALIB_STAGE_DENOISE = 1, DIFFCALIB_STAGE_DECODE = 2 };

typedef struct diffcalib_calibrator diffcalib_calibrator;

typedef struct {
  const char* model;             /* model folder; NULL or "": the shipped model */
  int fp16;                      /* 0: fp32, 1: fp16 */
  const char* device;            /* Vulkan device index or name substring; NULL or "": the best one */
  double max_device_memory_gib;  /* 0: the device heap (3/4 of RAM on CPU devices) */
} diffcalib_open_options;

typedef struct {
  int steps, ensemble;           /* DDIM steps, ensemble members */
  uint64_t seed;                 /* of the initial noise */
  int one_dof;                   /* 0: the 4-DoF solver, 1: the 1-DoF one */
  int processing_width, processing_height; /* 0: the model's processing size */
  const char* out_dir;           /* non-NULL: every output file of `diffcalib calibrate` goes there */
} diffcalib_run_options;

typedef struct {
  double fx, fy, cx, cy;         /* pixels, at the image's size */
  int64_t width, height;         /* the image's size (EXIF orientation applied) */
  double fx_std, fy_std;         /* spread over the members, each map solved alone */
  double inlier_ratio_x, inlier_ratio_y;
  int64_t map_width, map_height; /* size of the maps diffcalib_last_maps copies */
} diffcalib_result;

/* Called after the encode, after every U-Net call (member-steps done of ensemble x
 * steps) and after each member's decode. Returning 0 stops the run: the call then
 * returns DIFFCALIB_CANCELLED, and the handle stays usable. */
typedef int (*diffcalib_progress_fn)(int stage, int64_t done, int64_t total, void* user);

/* The library's version, "MAJOR.MINOR.PATCH" (the shared library's soname carries MAJOR.MINOR). */
const char* diffcalib_version(void);

void diffcalib_run_options_default(diffcalib_run_options* o);

/* NULL on failure (err says why). */
diffcalib_calibrator* diffcalib_open(const diffcalib_open_options* o, char* err, size_t err_size);
/* Frees the calibrator and its device memory. A process may also exit with
   calibrators still open (docs/embedding.md, "Threads and processes"). */
void diffcalib_close(diffcalib_calibrator* cal);

int diffcalib_calibrate_file(diffcalib_calibrator* cal, const char* path, const diffcalib_run_options* o,
                             diffcalib_progress_fn progress, void* user, diffcalib_result* result, char* err,
                             size_t err_size);
/* rgb: height rows of width pixels of 3 floats in [0, 1] (row-major, interleaved). */
int diffcalib_calibrate_rgb(diffcalib_calibrator* cal, const float* rgb, int64_t width, int64_t height,
                            const diffcalib_run_options* o, diffcalib_progress_fn progress, void* user,
                            diffcalib_result* result, char* err, size_t err_size);

/* The maps of the handle's last successful calibration: incident (map_height x
 * map_width x 3 floats) and depth (map_height x map_width), either may be NULL;
 * the counts are the buffers' sizes in floats and must fit the maps. */
int diffcalib_last_maps(const diffcalib_calibrator* cal, float* incident, size_t incident_count, float* depth,
                        size_t depth_count, char* err, size_t err_size);

#ifdef __cplusplus
}
#endif

#endif /* DIFFCALIB_C_API_H */
