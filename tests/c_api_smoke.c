/* The C API from a C program (compiled as C11): open, calibrate a file and pixels,
 * progress, cancel, errors, the maps. Exit status 0 when every check holds.
 *   c_api_smoke MODEL_DIR IMAGE VERSION */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "calib/c_api.h"

static int failures = 0;
#define CHECK(cond, ...)                                 \
  do {                                                   \
    if (!(cond)) {                                       \
      fprintf(stderr, "FAIL line %d: ", __LINE__);       \
      fprintf(stderr, __VA_ARGS__);                      \
      fprintf(stderr, "\n");                             \
      ++failures;                                        \
    }                                                    \
  } while (0)

static int reports[3];
static int count(int stage, int64_t done, int64_t total, void* user) {
  (void)done, (void)total, (void)user;
  if (stage >= 0 && stage < 3) ++reports[stage];
  return 1;
}
static int stop_in_denoise(int stage, int64_t done, int64_t total, void* user) {
  (void)done, (void)total;
  ++*(int*)user;
  return stage != DIFFCALIB_STAGE_DENOISE;
}

int main(int argc, char** argv) {
  if (argc != 4) return 2;
  CHECK(strcmp(diffcalib_version(), argv[3]) == 0, "version '%s', the project's is '%s'", diffcalib_version(), argv[3]);
  char err[512];
  diffcalib_open_options bad = {0};
  bad.model = "/no/such/model";
  CHECK(diffcalib_open(&bad, err, sizeof err) == NULL, "a missing model opened");
  CHECK(strstr(err, "/no/such/model") != NULL, "the error does not name the folder: %s", err);

  diffcalib_open_options oo = {0};
  oo.model = argv[1];
  diffcalib_calibrator* cal = diffcalib_open(&oo, err, sizeof err);
  if (!cal) {
    fprintf(stderr, "FAIL: open: %s\n", err);
    return 1;
  }
  diffcalib_run_options ro;
  diffcalib_run_options_default(&ro);
  CHECK(ro.steps == 10 && ro.ensemble == 10 && ro.seed == 42 && ro.one_dof == 0, "defaults differ from the CLI's");
  ro.processing_width = 64, ro.processing_height = 48, ro.ensemble = 2, ro.steps = 3;

  diffcalib_result r;
  int s = diffcalib_calibrate_file(cal, argv[2], &ro, count, NULL, &r, err, sizeof err);
  CHECK(s == DIFFCALIB_OK, "calibrate_file: %s", err);
  CHECK(r.fx > 0 && r.fy > 0 && r.width == 64 && r.height == 48, "result fx %f fy %f %lldx%lld", r.fx, r.fy,
        (long long)r.width, (long long)r.height);
  CHECK(r.map_width == 64 && r.map_height == 48, "maps %lldx%lld", (long long)r.map_width, (long long)r.map_height);
  CHECK(reports[0] == 1 && reports[1] == 3 && reports[2] == 2, "reports %d %d %d (want 1 encode, 3 U-Net calls, 2 decodes)",
        reports[0], reports[1], reports[2]);
  printf("c: fx %.4f fy %.4f cx %.4f cy %.4f\n", r.fx, r.fy, r.cx, r.cy);

  float small[10];
  CHECK(diffcalib_last_maps(cal, small, 10, NULL, 0, err, sizeof err) == DIFFCALIB_ERROR, "a short buffer was filled");
  float* incident = malloc(sizeof(float) * 64 * 48 * 3);
  float* depth = malloc(sizeof(float) * 64 * 48);
  CHECK(diffcalib_last_maps(cal, incident, 64 * 48 * 3, depth, 64 * 48, err, sizeof err) == DIFFCALIB_OK, "maps: %s", err);
  int clipped = 1; /* the members' maps are clipped to [-1, 1] before they are averaged */
  for (int i = 0; i < 64 * 48 * 3; ++i) clipped &= incident[i] >= -1.0f && incident[i] <= 1.0f;
  for (int i = 0; i < 64 * 48; ++i) clipped &= depth[i] >= -1.0f && depth[i] <= 1.0f;
  CHECK(clipped, "a map value outside [-1, 1]");

  int calls = 0;
  s = diffcalib_calibrate_file(cal, argv[2], &ro, stop_in_denoise, &calls, &r, err, sizeof err);
  CHECK(s == DIFFCALIB_CANCELLED && strcmp(err, "cancelled") == 0, "cancel gave %d '%s'", s, err);
  CHECK(calls == 2, "%d progress calls before the stop (want the encode and one U-Net call)", calls);

  s = diffcalib_calibrate_file(cal, "/no/such/image.png", &ro, NULL, NULL, &r, err, sizeof err);
  CHECK(s == DIFFCALIB_ERROR && strstr(err, "/no/such/image.png") != NULL, "a missing image gave %d '%s'", s, err);

  /* pixels from the caller: a horizontal gradient, 80 x 40 */
  float* rgb = malloc(sizeof(float) * 80 * 40 * 3);
  for (int i = 0; i < 80 * 40 * 3; ++i) rgb[i] = (float)((i / 3) % 80) / 79.0f;
  s = diffcalib_calibrate_rgb(cal, rgb, 80, 40, &ro, NULL, NULL, &r, err, sizeof err);
  CHECK(s == DIFFCALIB_OK && r.width == 80 && r.height == 40, "calibrate_rgb: %d %s", s, err);
  s = diffcalib_calibrate_rgb(cal, rgb, 0, 40, &ro, NULL, NULL, &r, err, sizeof err);
  CHECK(s == DIFFCALIB_ERROR && err[0] != 0, "a 0-wide image gave %d", s);

  free(rgb), free(depth), free(incident);
  diffcalib_close(cal);
  if (failures == 0) printf("ok\n");
  return failures == 0 ? 0 : 1;
}
