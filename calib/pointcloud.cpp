#include "calib/pointcloud.h"

#define TINYGLTF_IMPLEMENTATION
#define TINYGLTF_NO_STB_IMAGE
#define TINYGLTF_NO_STB_IMAGE_WRITE
#define TINYGLTF_NO_EXTERNAL_IMAGE
#include <tiny_gltf.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>

#include "engine/error.h"

namespace diffcalib::calib {

PointCloud make_point_cloud(const HostTensor& depth, const HostTensor& colour, const Intrinsics& k,
                            const DepthToPoints& d) {
  const int64_t H = depth.shape[0], W = depth.shape[1];
  check(colour.shape == Shape{3, H, W} && k.width == W && k.height == H, "point cloud: depth, colour and intrinsics sizes differ");
  auto [lo, hi] = std::minmax_element(depth.data.begin(), depth.data.end());
  const double range = std::max(static_cast<double>(*hi - *lo), 1e-9);
  PointCloud pc;
  pc.xyz.reserve(static_cast<size_t>(3 * H * W));
  pc.rgb.reserve(static_cast<size_t>(3 * H * W));
  const size_t plane = static_cast<size_t>(H * W);
  for (int64_t j = 0; j < H; ++j)
    for (int64_t i = 0; i < W; ++i) {
      const size_t p = static_cast<size_t>(j * W + i);
      const double rel = (depth.data[p] - *lo) / range;
      const double z = d.near + (d.far - d.near) * rel;
      pc.xyz.push_back(static_cast<float>((i + 0.5 - k.cx) * z / k.fx));
      pc.xyz.push_back(static_cast<float>((j + 0.5 - k.cy) * z / k.fy));
      pc.xyz.push_back(static_cast<float>(z));
      for (size_t c = 0; c < 3; ++c)
        pc.rgb.push_back(static_cast<uint8_t>(std::lround(std::clamp(colour.data[c * plane + p], 0.0f, 1.0f) * 255.0f)));
    }
  return pc;
}

void write_ply(const std::string& path, const PointCloud& pc) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f << "ply\nformat binary_little_endian 1.0\ncomment diffcalib point cloud (OpenCV camera frame)\n"
    << "element vertex " << pc.size() << "\nproperty float x\nproperty float y\nproperty float z\n"
    << "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";
  for (size_t i = 0; i < pc.size(); ++i) {
    f.write(reinterpret_cast<const char*>(&pc.xyz[3 * i]), 12);
    f.write(reinterpret_cast<const char*>(&pc.rgb[3 * i]), 3);
  }
  check(static_cast<bool>(f), path, ": write failed");
}

void write_glb(const std::string& path, const PointCloud& pc, const Intrinsics& k, const Intrinsics& image_k) {
  tinygltf::Model m;
  m.asset.version = "2.0";
  m.asset.generator = "diffcalib";
  const size_t n = pc.size();
  check(n > 0, "point cloud is empty");
  // positions in glTF's frame (y up, camera looking down -z), then colours
  std::vector<float> pos(3 * n);
  float mn[3] = {INFINITY, INFINITY, INFINITY}, mx[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (size_t i = 0; i < n; ++i) {
    float v[3] = {pc.xyz[3 * i], -pc.xyz[3 * i + 1], -pc.xyz[3 * i + 2]};
    for (int c = 0; c < 3; ++c) {
      pos[3 * i + c] = v[c];
      mn[c] = std::min(mn[c], v[c]);
      mx[c] = std::max(mx[c], v[c]);
    }
  }
  tinygltf::Buffer buf;
  buf.data.resize(pos.size() * 4 + ((3 * n + 3) / 4) * 4);
  std::memcpy(buf.data.data(), pos.data(), pos.size() * 4);
  std::memcpy(buf.data.data() + pos.size() * 4, pc.rgb.data(), 3 * n);
  m.buffers.push_back(std::move(buf));
  tinygltf::BufferView pv, cv;
  pv.buffer = 0, pv.byteOffset = 0, pv.byteLength = pos.size() * 4, pv.target = TINYGLTF_TARGET_ARRAY_BUFFER;
  cv.buffer = 0, cv.byteOffset = pos.size() * 4, cv.byteLength = 3 * n, cv.target = TINYGLTF_TARGET_ARRAY_BUFFER;
  m.bufferViews = {pv, cv};
  tinygltf::Accessor pa, ca;
  pa.bufferView = 0, pa.componentType = TINYGLTF_COMPONENT_TYPE_FLOAT, pa.count = n, pa.type = TINYGLTF_TYPE_VEC3;
  pa.minValues = {mn[0], mn[1], mn[2]}, pa.maxValues = {mx[0], mx[1], mx[2]};
  ca.bufferView = 1, ca.componentType = TINYGLTF_COMPONENT_TYPE_UNSIGNED_BYTE, ca.count = n, ca.type = TINYGLTF_TYPE_VEC3;
  ca.normalized = true;
  m.accessors = {pa, ca};
  tinygltf::Primitive prim;
  prim.attributes["POSITION"] = 0;
  prim.attributes["COLOR_0"] = 1;
  prim.mode = TINYGLTF_MODE_POINTS;
  tinygltf::Mesh mesh;
  mesh.name = "points";
  mesh.primitives.push_back(prim);
  m.meshes.push_back(mesh);
  tinygltf::Camera cam;
  cam.type = "perspective";
  cam.name = "estimated";
  cam.perspective.yfov = 2.0 * std::atan(k.height / (2.0 * k.fy));
  // aspectRatio = tan(fov_x / 2) / tan(fov_y / 2): both fields of view are kept even when fx != fy
  cam.perspective.aspectRatio = (k.width * k.fy) / (k.height * k.fx);
  cam.perspective.znear = 0.01;
  cam.perspective.zfar = 100;  // written either way by the writer: a far plane past every point (z <= 4)
  using V = tinygltf::Value;
  auto row = [](double a, double b, double c) { return V(V::Array{V(a), V(b), V(c)}); };
  const Intrinsics& q = image_k;
  cam.extras = V(V::Object{{"diffcalib", V(V::Object{
      {"fx", V(q.fx)}, {"fy", V(q.fy)}, {"cx", V(q.cx)}, {"cy", V(q.cy)},
      {"width", V(static_cast<int>(q.width))}, {"height", V(static_cast<int>(q.height))},
      {"K", V(V::Array{row(q.fx, 0, q.cx), row(0, q.fy, q.cy), row(0, 0, 1)})},
      {"model", V(std::string("pinhole, no distortion"))},
      {"pixels", V(std::string("OpenCV: x right, y down, pixel (0, 0) spans [0, 1] x [0, 1]"))}})}});
  m.cameras.push_back(cam);
  tinygltf::Node points_node, camera_node;
  points_node.name = "points";
  points_node.mesh = 0;
  camera_node.name = "camera";
  camera_node.camera = 0;
  m.nodes = {points_node, camera_node};
  tinygltf::Scene scene;
  scene.nodes = {0, 1};
  m.scenes.push_back(scene);
  m.defaultScene = 0;
  tinygltf::TinyGLTF writer;
  check(writer.WriteGltfSceneToFile(&m, path, false, false, false, true), path, ": cannot write glTF");
}

}  // namespace diffcalib::calib
