#include "synth/scene.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>

namespace diffcalib::synth {
namespace {

constexpr double kPi = 3.14159265358979323846;

uint64_t mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// SplitMix64: a tiny integer generator with exactly defined output everywhere.
// The seed is mixed into the starting state: a state of seed * increment would
// make seed s + 1's stream seed s's shifted by one draw, so neighbouring samples
// would share their draws (and often their scenes).
class Random {
 public:
  explicit Random(uint64_t seed) : state_(mix64(seed + 0x632BE59BD9B4E019ull)) {}
  uint64_t next() { return mix64(state_ += 0x9E3779B97F4A7C15ull); }
  double uniform() { return static_cast<double>(next() >> 11) * (1.0 / 9007199254740992.0); }
  double uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }
  int integer(int lo, int hi) { return lo + static_cast<int>(next() % static_cast<uint64_t>(hi - lo + 1)); }
  bool chance(double p) { return uniform() < p; }

 private:
  uint64_t state_;
};

struct Vec3 {
  double x = 0, y = 0, z = 0;
  Vec3 operator+(const Vec3& o) const { return {x + o.x, y + o.y, z + o.z}; }
  Vec3 operator-(const Vec3& o) const { return {x - o.x, y - o.y, z - o.z}; }
  Vec3 operator*(double s) const { return {x * s, y * s, z * s}; }
  Vec3 operator*(const Vec3& o) const { return {x * o.x, y * o.y, z * o.z}; }
  double operator[](int i) const { return i == 0 ? x : (i == 1 ? y : z); }
};
double dot(const Vec3& a, const Vec3& b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
Vec3 mix(const Vec3& a, const Vec3& b, double t) { return a * (1 - t) + b * t; }

// Hash-based value noise in 2D with smooth interpolation, and its fractal sum.
double lattice(int64_t x, int64_t y, uint64_t salt) {
  uint64_t h = static_cast<uint64_t>(x) * 0x8DA6B343ull ^ static_cast<uint64_t>(y) * 0xD8163841ull ^ salt;
  h = (h ^ (h >> 29)) * 0xBF58476D1CE4E5B9ull;
  h ^= h >> 32;
  return static_cast<double>(h & 0xFFFFFF) / 16777215.0;
}
double value_noise(double x, double y, uint64_t salt) {
  const double fx = std::floor(x), fy = std::floor(y);
  const int64_t ix = static_cast<int64_t>(fx), iy = static_cast<int64_t>(fy);
  double tx = x - fx, ty = y - fy;
  tx = tx * tx * (3 - 2 * tx);
  ty = ty * ty * (3 - 2 * ty);
  const double a = lattice(ix, iy, salt), b = lattice(ix + 1, iy, salt);
  const double c = lattice(ix, iy + 1, salt), d = lattice(ix + 1, iy + 1, salt);
  return (a * (1 - tx) + b * tx) * (1 - ty) + (c * (1 - tx) + d * tx) * ty;
}
double fractal_noise(double x, double y, uint64_t salt) {
  double sum = 0, amplitude = 0.5;
  for (int octave = 0; octave < 4; ++octave) {
    sum += amplitude * value_noise(x, y, salt + static_cast<uint64_t>(octave) * 7919u);
    x *= 2.03;
    y *= 2.03;
    amplitude *= 0.5;
  }
  return sum / 0.9375;
}

enum class Pattern { plain, grid, bricks, tiles, wood, noise, windows, sky };

// A texture is a pattern over a surface's own 2D coordinates in metres, so its
// scale is physical and its lines converge as real ones do.
struct Texture {
  Pattern pattern = Pattern::plain;
  Vec3 base, accent;
  double period = 1.0;  // metres
  double line = 0.05;   // line / mortar width as a fraction of the period
  uint64_t salt = 0;

  Vec3 colour(double s, double t) const {
    const double n = fractal_noise(s * 3.0, t * 3.0, salt);
    const Vec3 grain = base * (0.85 + 0.3 * n);
    switch (pattern) {
      case Pattern::plain:
      case Pattern::sky:
        return grain;
      case Pattern::grid: {
        const double u = s / period - std::floor(s / period), v = t / period - std::floor(t / period);
        return (u < line || v < line) ? accent : grain;
      }
      case Pattern::bricks: {
        const double row = std::floor(t / period);
        const double shifted = s / (2 * period) + (static_cast<int64_t>(row) % 2 == 0 ? 0.0 : 0.5);
        const double u = shifted - std::floor(shifted), v = t / period - row;
        if (u < line * 0.5 || v < line) return accent;
        const double tint = lattice(static_cast<int64_t>(std::floor(shifted)), static_cast<int64_t>(row), salt);
        return grain * (0.8 + 0.4 * tint);
      }
      case Pattern::tiles: {
        const double fu = std::floor(s / period), fv = std::floor(t / period);
        const double u = s / period - fu, v = t / period - fv;
        if (u < line || v < line) return accent * 0.9;
        return (static_cast<int64_t>(fu + fv) % 2 == 0) ? grain : mix(grain, accent, 0.45);
      }
      case Pattern::wood: {
        const double plank = std::floor(t / period);
        const double rings = std::sin((s * 6.0 + 4.0 * fractal_noise(s * 0.7, t * 9.0, salt + 11)) * 2.0 + plank * 1.7);
        const double v = t / period - plank;
        if (v < line) return base * 0.45;
        return mix(grain, accent, 0.5 + 0.5 * rings);
      }
      case Pattern::noise:
        return mix(base, accent, fractal_noise(s / period, t / period, salt));
      case Pattern::windows: {
        const double u = s / period - std::floor(s / period), v = t / period - std::floor(t / period);
        const bool glass = u > 0.25 && u < 0.75 && v > 0.3 && v < 0.8;
        return glass ? accent * (0.7 + 0.5 * lattice(static_cast<int64_t>(std::floor(s / period)),
                                                     static_cast<int64_t>(std::floor(t / period)), salt))
                     : grain;
      }
    }
    return grain;
  }
};

// An oriented box: centre, half extents along its local axes, rotation about
// the vertical (y) axis. `inside` boxes (room shells, the sky) are seen from
// within, so the far side of the slab is the visible one.
struct Box {
  Vec3 centre, half;
  double yaw = 0;
  bool inside = false;
  bool casts_shadow = true;
  std::array<Texture, 3> faces;  // by face axis: x faces, y faces (floor/top), z faces
  std::array<Texture, 2> y_faces_split;  // [0] = bottom face (y-), [1] = top face (y+); used when split_y
  bool split_y = false;
};

struct Hit {
  double t = std::numeric_limits<double>::infinity();
  int box = -1;
  int axis = 0;
  double sign = 1;  // which face along the axis: -1 or +1 in local coordinates
  Vec3 local;       // hit point in the box's local frame
};

Vec3 rotate_y(const Vec3& v, double angle) {
  const double c = std::cos(angle), s = std::sin(angle);
  return {c * v.x + s * v.z, v.y, -s * v.x + c * v.z};
}

// Slab test in the box's frame; returns the visible face's distance or infinity.
bool intersect(const Box& box, const Vec3& origin, const Vec3& dir, double t_min, Hit& hit, int index) {
  const Vec3 o = rotate_y(origin - box.centre, -box.yaw), d = rotate_y(dir, -box.yaw);
  double t_near = -std::numeric_limits<double>::infinity(), t_far = std::numeric_limits<double>::infinity();
  int axis_near = 0, axis_far = 0;
  double sign_near = 1, sign_far = 1;
  for (int a = 0; a < 3; ++a) {
    const double oa = o[a], da = d[a], h = box.half[a];
    if (std::abs(da) < 1e-12) {
      if (oa < -h || oa > h) return false;
      continue;
    }
    double t0 = (-h - oa) / da, t1 = (h - oa) / da;
    double s0 = -1, s1 = 1;
    if (t0 > t1) {
      std::swap(t0, t1);
      std::swap(s0, s1);
    }
    if (t0 > t_near) { t_near = t0; axis_near = a; sign_near = s0; }
    if (t1 < t_far) { t_far = t1; axis_far = a; sign_far = s1; }
  }
  if (t_near > t_far) return false;
  double t;
  int axis;
  double sign;
  if (box.inside) {
    t = t_far; axis = axis_far; sign = sign_far;
  } else {
    t = t_near; axis = axis_near; sign = sign_near;
  }
  if (t <= t_min || t >= hit.t) return false;
  hit.t = t;
  hit.box = index;
  hit.axis = axis;
  hit.sign = sign;
  hit.local = o + d * t;
  return true;
}

struct Light {
  bool directional = false;
  Vec3 position_or_direction;  // towards the light for a directional one
  Vec3 colour;
  double ambient = 0.25;
};

struct Scene {
  std::vector<Box> boxes;
  Light light;
  Vec3 fog_colour;
  double fog_distance = 0;  // 0 = no fog
  int sky = -1;             // index of the sky box (emissive), or -1
};

Hit trace(const Scene& scene, const Vec3& origin, const Vec3& dir, double t_min = 1e-6) {
  Hit hit;
  for (size_t i = 0; i < scene.boxes.size(); ++i) intersect(scene.boxes[i], origin, dir, t_min, hit, static_cast<int>(i));
  return hit;
}

bool occluded(const Scene& scene, const Vec3& origin, const Vec3& dir, double distance) {
  for (size_t i = 0; i < scene.boxes.size(); ++i) {
    const Box& box = scene.boxes[i];
    if (!box.casts_shadow) continue;
    Hit hit;
    hit.t = distance;
    if (intersect(box, origin, dir, 1e-4, hit, static_cast<int>(i))) return true;
  }
  return false;
}

Vec3 shade(const Scene& scene, const Vec3& origin, const Vec3& dir, const Hit& hit) {
  if (hit.box < 0) return scene.fog_colour;
  const Box& box = scene.boxes[hit.box];
  // Surface coordinates: the two local axes other than the face's normal axis.
  const int a0 = hit.axis == 0 ? 2 : 0, a1 = hit.axis == 1 ? 2 : 1;
  const double s = hit.local[a0] + box.half[a0], t = hit.local[a1] + box.half[a1];
  const Texture& texture = (hit.axis == 1 && box.split_y) ? box.y_faces_split[hit.sign > 0 ? 1 : 0] : box.faces[hit.axis];
  if (texture.pattern == Pattern::sky) {
    const double up = std::max(0.0, dir.y / std::sqrt(dot(dir, dir)));
    return mix(texture.base, texture.accent, std::pow(up, 0.6));
  }
  const Vec3 albedo = texture.colour(s, t);
  Vec3 normal_local;
  if (hit.axis == 0) normal_local = {hit.sign, 0, 0};
  if (hit.axis == 1) normal_local = {0, hit.sign, 0};
  if (hit.axis == 2) normal_local = {0, 0, hit.sign};
  if (box.inside) normal_local = normal_local * -1.0;
  const Vec3 normal = rotate_y(normal_local, box.yaw);
  const Vec3 point = origin + dir * hit.t;

  Vec3 to_light;
  double distance, falloff = 1.0;
  if (scene.light.directional) {
    to_light = scene.light.position_or_direction;
    distance = 1e9;
  } else {
    const Vec3 delta = scene.light.position_or_direction - point;
    distance = std::sqrt(dot(delta, delta));
    to_light = delta * (1.0 / distance);
    falloff = 9.0 / (9.0 + distance * distance);
  }
  double diffuse = std::max(0.0, dot(normal, to_light)) * falloff;
  if (diffuse > 0 && occluded(scene, point + normal * 1e-4, to_light, distance)) diffuse = 0;
  // A fixed hemisphere term keeps faces away from the light distinguishable.
  const double sky_term = 0.5 + 0.5 * normal.y;
  Vec3 colour = albedo * (scene.light.colour * diffuse + Vec3{1, 1, 1} * (scene.light.ambient * (0.7 + 0.3 * sky_term)));
  if (scene.fog_distance > 0) {
    const double fog = 1.0 - std::exp(-hit.t * std::sqrt(dot(dir, dir)) / scene.fog_distance);
    colour = mix(colour, scene.fog_colour, fog);
  }
  return colour;
}

Vec3 random_colour(Random& rng, double lo, double hi) {
  const double level = rng.uniform(lo, hi);
  const Vec3 tint{rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0)};
  return tint * level;
}

Texture random_texture(Random& rng, std::initializer_list<Pattern> allowed, double min_period, double max_period) {
  Texture texture;
  texture.pattern = *(allowed.begin() + rng.integer(0, static_cast<int>(allowed.size()) - 1));
  texture.base = random_colour(rng, 0.3, 0.95);
  texture.accent = rng.chance(0.5) ? random_colour(rng, 0.05, 0.4) : random_colour(rng, 0.5, 1.0);
  texture.period = std::exp(rng.uniform(std::log(min_period), std::log(max_period)));
  texture.line = rng.uniform(0.03, 0.12);
  texture.salt = rng.next();
  return texture;
}

Box solid_box(Random& rng, const Vec3& centre, const Vec3& half, double yaw, std::initializer_list<Pattern> patterns,
              double min_period, double max_period) {
  Box box;
  box.centre = centre;
  box.half = half;
  box.yaw = yaw;
  const Texture texture = random_texture(rng, patterns, min_period, max_period);
  box.faces = {texture, texture, texture};
  if (rng.chance(0.4)) box.faces[1] = random_texture(rng, patterns, min_period, max_period);
  return box;
}

struct Pose {
  Vec3 position;
  double yaw = 0, pitch = 0, roll = 0;  // radians; yaw about y, pitch about camera x (positive = up), roll about z
};

// Camera frame (x right, y down, z forward) to world (y up).
Vec3 camera_to_world(const Pose& pose, const Vec3& d) {
  // roll about the optical axis
  const double cr = std::cos(pose.roll), sr = std::sin(pose.roll);
  Vec3 v{cr * d.x - sr * d.y, sr * d.x + cr * d.y, d.z};
  // flip to y up
  v = {v.x, -v.y, v.z};
  // pitch about x (positive looks up)
  const double cp = std::cos(pose.pitch), sp = std::sin(pose.pitch);
  v = {v.x, cp * v.y + sp * v.z, -sp * v.y + cp * v.z};
  return rotate_y(v, pose.yaw);
}

Pose build_room(Random& rng, Scene& scene) {
  const double width = rng.uniform(3.5, 9.0), length = rng.uniform(4.0, 12.0), height = rng.uniform(2.4, 4.0);
  Box shell;
  shell.inside = true;
  shell.centre = {0, height / 2, 0};
  shell.half = {width / 2, height / 2, length / 2};
  shell.split_y = true;
  const Texture walls = random_texture(rng, {Pattern::plain, Pattern::bricks, Pattern::grid, Pattern::noise, Pattern::tiles}, 0.15, 0.8);
  const Texture end_walls = rng.chance(0.5) ? walls : random_texture(rng, {Pattern::plain, Pattern::bricks, Pattern::grid, Pattern::noise}, 0.15, 0.8);
  shell.faces = {walls, walls, end_walls};
  shell.y_faces_split = {random_texture(rng, {Pattern::wood, Pattern::tiles, Pattern::grid, Pattern::noise}, 0.2, 0.9),
                         random_texture(rng, {Pattern::plain, Pattern::tiles, Pattern::grid}, 0.4, 1.2)};
  scene.boxes.push_back(shell);

  const int furniture = rng.integer(3, 9);
  for (int i = 0; i < furniture; ++i) {
    const Vec3 half{rng.uniform(0.2, 0.9), rng.uniform(0.2, 1.0), rng.uniform(0.2, 0.9)};
    const Vec3 centre{rng.uniform(-width / 2 + 0.3, width / 2 - 0.3), half.y, rng.uniform(-length / 2 + 0.3, length / 2 - 0.3)};
    const double yaw = rng.chance(0.5) ? 0.0 : rng.uniform(-kPi, kPi);
    scene.boxes.push_back(solid_box(rng, centre, half, yaw, {Pattern::plain, Pattern::wood, Pattern::grid, Pattern::noise, Pattern::tiles}, 0.05, 0.4));
  }
  // A few boxes stacked on others, and thin panels on the walls (pictures, doors).
  const int panels = rng.integer(0, 4);
  for (int i = 0; i < panels; ++i) {
    const bool side = rng.chance(0.5);
    const double sign = rng.chance(0.5) ? 1.0 : -1.0;
    const Vec3 half = side ? Vec3{0.02, rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.9)} : Vec3{rng.uniform(0.2, 0.9), rng.uniform(0.2, 0.8), 0.02};
    Vec3 centre = side ? Vec3{sign * (width / 2 - 0.02), rng.uniform(0.9, height - 0.9), rng.uniform(-length / 3, length / 3)}
                       : Vec3{rng.uniform(-width / 3, width / 3), rng.uniform(0.9, height - 0.9), sign * (length / 2 - 0.02)};
    scene.boxes.push_back(solid_box(rng, centre, half, 0.0, {Pattern::plain, Pattern::grid, Pattern::noise}, 0.05, 0.3));
  }

  scene.light.directional = false;
  scene.light.position_or_direction = {rng.uniform(-width / 3, width / 3), height - 0.3, rng.uniform(-length / 3, length / 3)};
  scene.light.colour = Vec3{1.0, rng.uniform(0.85, 1.0), rng.uniform(0.7, 1.0)} * rng.uniform(0.9, 1.6);
  scene.light.ambient = rng.uniform(0.15, 0.4);

  Pose pose;
  pose.position = {rng.uniform(-width / 2 + 0.4, width / 2 - 0.4), rng.uniform(1.0, std::min(2.0, height - 0.3)),
                   rng.uniform(-length / 2 + 0.4, length / 2 - 0.4)};
  pose.yaw = rng.uniform(-kPi, kPi);
  pose.pitch = rng.uniform(-0.35, 0.15);
  pose.roll = rng.uniform(-0.08, 0.08);
  // Keep the camera out of the furniture: step it up above any box it starts in.
  for (size_t i = 1; i < scene.boxes.size(); ++i) {
    const Box& box = scene.boxes[i];
    const Vec3 local = rotate_y(pose.position - box.centre, -box.yaw);
    if (std::abs(local.x) < box.half.x + 0.1 && std::abs(local.y) < box.half.y + 0.1 && std::abs(local.z) < box.half.z + 0.1)
      pose.position.y = std::min(height - 0.1, box.centre.y + box.half.y + 0.3);
  }
  return pose;
}

Pose build_street(Random& rng, Scene& scene) {
  const double half_width = rng.uniform(4.0, 12.0);
  Box sky;
  sky.inside = true;
  sky.casts_shadow = false;
  sky.centre = {0, 0, 0};
  sky.half = {160, 160, 160};
  Texture sky_texture;
  sky_texture.pattern = Pattern::sky;
  sky_texture.base = Vec3{0.85, 0.88, 0.92} * rng.uniform(0.8, 1.0);
  sky_texture.accent = Vec3{rng.uniform(0.25, 0.5), rng.uniform(0.45, 0.65), rng.uniform(0.75, 1.0)};
  sky.faces = {sky_texture, sky_texture, sky_texture};
  scene.sky = static_cast<int>(scene.boxes.size());
  scene.boxes.push_back(sky);

  Box ground;
  ground.centre = {0, -0.5, 0};
  ground.half = {150, 0.5, 150};
  ground.casts_shadow = false;
  const Texture road = random_texture(rng, {Pattern::noise, Pattern::grid, Pattern::tiles}, 0.5, 4.0);
  ground.faces = {road, road, road};
  scene.boxes.push_back(ground);

  for (int side = -1; side <= 1; side += 2) {
    // Sidewalk strip, then a row of buildings.
    Box walk;
    const double walk_width = rng.uniform(1.5, 4.0);
    walk.centre = {side * (half_width + walk_width / 2), 0.075, 0};
    walk.half = {walk_width / 2, 0.075, 140};
    const Texture paving = random_texture(rng, {Pattern::tiles, Pattern::grid, Pattern::bricks}, 0.3, 1.2);
    walk.faces = {paving, paving, paving};
    scene.boxes.push_back(walk);
    double z = -rng.uniform(60, 110);
    const double z_end = rng.uniform(60, 110);
    while (z < z_end) {
      const double length = rng.uniform(6, 25), depth = rng.uniform(8, 20), height = rng.uniform(4, 35);
      const double setback = rng.uniform(0, 2.0);
      const Vec3 centre{side * (half_width + walk_width + setback + depth / 2), height / 2, z + length / 2};
      Box building = solid_box(rng, centre, {depth / 2, height / 2, length / 2}, 0.0,
                               {Pattern::windows, Pattern::bricks, Pattern::grid, Pattern::plain, Pattern::tiles}, 1.0, 3.5);
      scene.boxes.push_back(building);
      z += length + (rng.chance(0.3) ? rng.uniform(1, 8) : 0.0);
    }
  }
  const int cars = rng.integer(0, 8);
  for (int i = 0; i < cars; ++i) {
    const Vec3 half{rng.uniform(0.8, 1.0), rng.uniform(0.6, 0.9), rng.uniform(1.8, 2.5)};
    const Vec3 centre{rng.uniform(-half_width + 1.2, half_width - 1.2), half.y, rng.uniform(-60, 60)};
    scene.boxes.push_back(solid_box(rng, centre, half, rng.uniform(-0.15, 0.15), {Pattern::plain, Pattern::noise}, 0.5, 2.0));
  }
  const int posts = rng.integer(0, 10);
  for (int i = 0; i < posts; ++i) {
    const double side = rng.chance(0.5) ? 1.0 : -1.0;
    const double h = rng.uniform(2.5, 6.0);
    scene.boxes.push_back(solid_box(rng, {side * (half_width + 0.5), h / 2, rng.uniform(-60, 60)}, {0.08, h / 2, 0.08}, 0.0,
                                    {Pattern::plain}, 1.0, 1.0));
  }

  const double elevation = rng.uniform(0.25, 1.2), azimuth = rng.uniform(-kPi, kPi);
  scene.light.directional = true;
  scene.light.position_or_direction = {std::cos(elevation) * std::cos(azimuth), std::sin(elevation), std::cos(elevation) * std::sin(azimuth)};
  scene.light.colour = Vec3{1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 0.95)} * rng.uniform(0.8, 1.3);
  scene.light.ambient = rng.uniform(0.2, 0.45);
  scene.fog_colour = sky_texture.base;
  scene.fog_distance = rng.chance(0.5) ? rng.uniform(80, 300) : 0.0;

  Pose pose;
  pose.position = {rng.uniform(-half_width + 1.0, half_width - 1.0), rng.uniform(1.3, 3.0), rng.uniform(-30, 30)};
  pose.yaw = (rng.chance(0.5) ? 0.0 : kPi) + rng.uniform(-1.0, 1.0);
  pose.pitch = rng.uniform(-0.2, 0.2);
  pose.roll = rng.uniform(-0.06, 0.06);
  return pose;
}

PinholeCamera random_camera(Random& rng, int long_side) {
  static constexpr std::array<std::pair<int, int>, 6> kAspects{{{4, 3}, {3, 2}, {16, 9}, {1, 1}, {3, 4}, {2, 3}}};
  const auto [aw, ah] = kAspects[static_cast<size_t>(rng.integer(0, static_cast<int>(kAspects.size()) - 1))];
  PinholeCamera camera;
  if (aw >= ah) {
    camera.width = long_side;
    camera.height = static_cast<int>(std::lround(static_cast<double>(long_side) * ah / aw));
  } else {
    camera.height = long_side;
    camera.width = static_cast<int>(std::lround(static_cast<double>(long_side) * aw / ah));
  }
  // Field of view along the longer side, 40-100 degrees; square pixels most of the time.
  const double fov = rng.uniform(40.0, 100.0) * kPi / 180.0;
  const double f = 0.5 * long_side / std::tan(fov / 2);
  const double aspect = rng.chance(0.6) ? 1.0 : rng.uniform(0.9, 1.1);
  camera.fx = f;
  camera.fy = f * aspect;
  camera.cx = camera.width * (0.5 + rng.uniform(-0.06, 0.06));
  camera.cy = camera.height * (0.5 + rng.uniform(-0.06, 0.06));
  return camera;
}

float srgb_encode(double linear) {
  const double c = std::clamp(linear, 0.0, 1.0);
  return static_cast<float>(c <= 0.0031308 ? 12.92 * c : 1.055 * std::pow(c, 1.0 / 2.4) - 0.055);
}

// Median z-depth over a coarse grid of rays: a view into a box face a hand's
// width away carries no calibration cue, so such draws are redrawn.
double median_view_depth(const Scene& scene, const Pose& pose, const PinholeCamera& cam) {
  std::vector<double> depths;
  for (int j = 0; j < 5; ++j)
    for (int i = 0; i < 5; ++i) {
      const double u = cam.width * (i + 0.5) / 5, v = cam.height * (j + 0.5) / 5;
      depths.push_back(trace(scene, pose.position, camera_to_world(pose, {(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0})).t);
    }
  std::nth_element(depths.begin(), depths.begin() + 12, depths.end());
  return depths[12];
}

}  // namespace

const char* scene_kind_name(SceneKind kind) { return kind == SceneKind::room ? "room" : "street"; }

std::vector<float> incident_map(const PinholeCamera& camera) {
  std::vector<float> map(static_cast<size_t>(camera.width) * camera.height * 3);
  for (int j = 0; j < camera.height; ++j)
    for (int i = 0; i < camera.width; ++i) {
      const double x = (i + 0.5 - camera.cx) / camera.fx, y = (j + 0.5 - camera.cy) / camera.fy;
      const double inv = 1.0 / std::sqrt(x * x + y * y + 1.0);
      float* out = &map[(static_cast<size_t>(j) * camera.width + i) * 3];
      out[0] = static_cast<float>(x * inv);
      out[1] = static_cast<float>(y * inv);
      out[2] = static_cast<float>(inv);
    }
  return map;
}

Sample render_sample(uint64_t seed, const SampleOptions& options) {
  Sample sample;
  Scene scene;
  Pose pose;
  double exposure = 1.0;
  for (uint64_t attempt = 0;; ++attempt) {
    Random rng(seed + attempt * 0x5851F42D4C957F2Dull);
    const bool street = options.room && options.street ? rng.chance(0.45) : options.street;
    sample.kind = street ? SceneKind::street : SceneKind::room;
    sample.camera = random_camera(rng, options.long_side);
    scene = Scene{};
    pose = street ? build_street(rng, scene) : build_room(rng, scene);
    exposure = rng.uniform(0.85, 1.25);
    if (attempt >= 50 || median_view_depth(scene, pose, sample.camera) >= (street ? 5.0 : 1.5)) break;
  }

  for (int c = 0; c < 3; ++c) {
    const Vec3 axis = camera_to_world(pose, {c == 0 ? 1.0 : 0.0, c == 1 ? 1.0 : 0.0, c == 2 ? 1.0 : 0.0});
    for (int r = 0; r < 3; ++r) sample.rotation[static_cast<size_t>(r * 3 + c)] = axis[r];
  }
  sample.position = {pose.position.x, pose.position.y, pose.position.z};

  const PinholeCamera& cam = sample.camera;
  const size_t pixels = static_cast<size_t>(cam.width) * cam.height;
  sample.rgb.assign(pixels * 3, 0.0f);
  sample.depth.assign(pixels, 0.0f);
  sample.incident = incident_map(cam);
  const int n = std::max(1, options.samples_per_axis);
  for (int j = 0; j < cam.height; ++j)
    for (int i = 0; i < cam.width; ++i) {
      const size_t p = static_cast<size_t>(j) * cam.width + i;
      // Depth at the pixel centre: the camera-frame ray has z = 1, so its
      // parameter at the hit is the z-depth.
      const Vec3 centre_ray = camera_to_world(pose, {(i + 0.5 - cam.cx) / cam.fx, (j + 0.5 - cam.cy) / cam.fy, 1.0});
      sample.depth[p] = static_cast<float>(trace(scene, pose.position, centre_ray).t);
      Vec3 sum;
      for (int sj = 0; sj < n; ++sj)
        for (int si = 0; si < n; ++si) {
          const double u = i + (si + 0.5) / n, v = j + (sj + 0.5) / n;
          const Vec3 dir = camera_to_world(pose, {(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0});
          sum = sum + shade(scene, pose.position, dir, trace(scene, pose.position, dir));
        }
      sum = sum * (exposure / (n * n));
      for (int c = 0; c < 3; ++c) sample.rgb[p * 3 + c] = srgb_encode(sum[c]);
    }
  return sample;
}

}  // namespace diffcalib::synth
