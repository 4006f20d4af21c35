// Procedural scenes with exact camera ground truth, for training and evaluating
// DiffCalib models: rooms and streets built from boxes and planes with
// procedural textures (grid, bricks, tiles, wood, noise), lit by a point light
// or a sun with shadows, seen through a pinhole camera with random intrinsics
// (fx != fy sometimes, principal point off centre, 40-100 degree field of view).
//
// Each sample is a pure function of its seed: the same seed gives the same
// bytes on every machine (integer RNG, no library distributions).
#pragma once
#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace diffcalib::synth {

struct PinholeCamera {
  int width = 0, height = 0;
  double fx = 0, fy = 0, cx = 0, cy = 0;  // pixels; pixel (i, j) has its centre at (i + 0.5, j + 0.5)
};

enum class SceneKind { room, street };
const char* scene_kind_name(SceneKind kind);

struct SampleOptions {
  int long_side = 192;          // image size along the longer side, in pixels
  int samples_per_axis = 2;     // supersampling of the colour image (n x n per pixel)
  bool room = true, street = true;  // which scene kinds the seed may draw
};

struct Sample {
  SceneKind kind = SceneKind::room;
  PinholeCamera camera;
  // Pose: world = rotation * camera + position. Camera axes as OpenCV (x right,
  // y down, z forward); world y is up, the ground (and a room's floor) is y = 0.
  std::array<double, 9> rotation{};  // row-major
  std::array<double, 3> position{};
  std::vector<float> rgb;       // [H, W, 3] in [0, 1], sRGB-encoded
  std::vector<float> depth;     // [H, W] z-depth in metres (distance along the optical axis) at pixel centres
  std::vector<float> incident;  // [H, W, 3] unit ray normalize(K^-1 [u, v, 1]) at pixel centres
};

// Draws the camera and the scene from `seed` and renders them.
Sample render_sample(uint64_t seed, const SampleOptions& options);

// The incident map of a camera (docs/reference.md's ground truth), [H, W, 3].
std::vector<float> incident_map(const PinholeCamera& camera);

}  // namespace diffcalib::synth
