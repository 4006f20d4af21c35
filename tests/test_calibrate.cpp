// `diffcalib calibrate` and `solve` as a user runs them: the reference's outputs
// through the command line, every output file read back, and bad input ending
// with one clear line, a non-zero exit and no intrinsics.json.
#include <gtest/gtest.h>
#include <OpenImageIO/imagebuf.h>
#include <OpenImageIO/imagebufalgo.h>
#include <OpenImageIO/imageio.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>

// the same configuration as calib/pointcloud.cpp, which holds the implementation
#define TINYGLTF_NO_STB_IMAGE
#define TINYGLTF_NO_STB_IMAGE_WRITE
#define TINYGLTF_NO_EXTERNAL_IMAGE
#include <tiny_gltf.h>

#include "calib/intrinsics.h"
#include "engine/io/image.h"
#include "engine/io/npy.h"
#include "tests/testing.h"

using namespace diffcalib;
using namespace diffcalib::testing;
namespace fs = std::filesystem;

namespace {

const std::string kSrc = DIFFCALIB_SOURCE_DIR;
const std::string kGolden = kSrc + "/tests/golden/";

CliRun run_cli(const std::string& args) { return run_command(std::string(DIFFCALIB_BINARY) + " " + args); }

// Lines of stderr other than warnings (the golden models' random weights give odd
// cameras, which are flagged on stderr).
int64_t lines_but_warnings(const std::string& err) {
  int64_t n = 0;
  size_t start = 0;
  for (size_t end; (end = err.find('\n', start)) != std::string::npos; start = end + 1)
    if (err.substr(start, end - start).find(": warning: ") == std::string::npos) ++n;
  return n;
}

class CalibrateCli : public TempDirTest {
 protected:
  std::string golden_args(const std::string& model, const std::string& variant, const fs::path& out) {
    return "calibrate " + kGolden + "pipeline_image.ppm --model " + model + " --processing-res 64x48 --ensemble 3 --steps 4 --noise " +
           kGolden + "pipeline_" + variant + "_noise.npy --precision fp32 --quiet --out " + out.string();
  }
  // Bad input: non-zero exit, one line on stderr containing `want`, no intrinsics.json.
  void expect_refused(const std::string& args, const std::string& want) {
    fs::path out = dir_ / "refused";
    CliRun r = run_cli(args + (args.rfind("solve", 0) == 0 ? "" : " --out " + out.string()));
    EXPECT_NE(r.code, 0) << args;
    EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << r.err;
    EXPECT_NE(r.err.find(want), std::string::npos) << "stderr: " << r.err;
    EXPECT_FALSE(fs::exists(out / "intrinsics.json"));
    if (fs::exists(out)) {
      for (auto& e : fs::directory_iterator(out)) ADD_FAILURE() << "left behind: " << e.path();
    }
  }
};

}  // namespace

TEST_F(CalibrateCli, ReproducesTheReferenceForBothConventions) {
  // the pcd convention: the same weights with its own manifest
  fs::path pcd = dir_ / "pcd-model";
  fs::create_directories(pcd);
  for (const char* sub : {"unet", "vae", "scheduler"}) fs::create_directory_symlink(kGolden + sub, pcd / sub);
  fs::copy_file(kGolden + "empty_text_embed.pt", pcd / "empty_text_embed.pt");
  fs::copy_file(kGolden + "diffcalib_pcd.json", pcd / "diffcalib.json");
  for (auto [variant, model] : {std::pair<std::string, std::string>{"best", kGolden}, {"pcd", pcd.string()}}) {
    fs::path out = dir_ / variant;
    CliRun r = run_cli(golden_args(model, variant, out));
    ASSERT_EQ(r.code, 0) << r.err;
    expect_close(io::read_npy((out / "incident.npy").string()), io::read_npy(kGolden + "pipeline_" + variant + "_incident.npy"),
                 0, 1e-4, variant + " incident.npy");
    expect_close(io::read_npy((out / "depth.npy").string()), io::read_npy(kGolden + "pipeline_" + variant + "_depth.npy"), 0,
                 1e-4, variant + " depth.npy");
  }
}

TEST_F(CalibrateCli, EveryOutputFileReadsBack) {
  fs::path out = dir_ / "out";
  CliRun r = run_cli(golden_args(kGolden, "best", out) + " --json");
  ASSERT_EQ(r.code, 0) << r.err;
  nlohmann::json j = nlohmann::json::parse(r.out);  // --json prints intrinsics.json
  std::ifstream f(out / "intrinsics.json");
  nlohmann::json file = nlohmann::json::parse(f);
  EXPECT_EQ(j, file);
  for (const char* key : {"fx", "fy", "cx", "cy", "width", "height", "fov_x_deg", "fov_y_deg", "solver",
                          "inlier_ratio_x", "inlier_ratio_y", "processing"})
    EXPECT_TRUE(j.contains(key)) << key;
  EXPECT_EQ(j["width"], 64);
  EXPECT_EQ(j["processing"]["height"], 48);
  EXPECT_EQ(j["framing"]["resize"], "squash");
  EXPECT_EQ(j["framing"]["region"], nlohmann::json::array({0, 0, 64, 48}));
  HostTensor incident = io::read_npy((out / "incident.npy").string());
  ASSERT_EQ(incident.shape, (Shape{48, 64, 3}));
  HostTensor exr = io::read_image_data((out / "incident.exr").string());
  EXPECT_EQ(exr.data, incident.data) << "incident.exr holds the same floats";
  HostTensor depth = io::read_npy((out / "depth.npy").string());
  EXPECT_EQ(depth.shape, (Shape{48, 64}));
  EXPECT_EQ(io::read_image_data((out / "depth.exr").string()).data, depth.data);
  for (const char* png : {"incident.png", "depth.png"}) {
    auto in = OIIO::ImageInput::open((out / png).string());
    ASSERT_TRUE(in) << png;
    EXPECT_EQ(in->spec().width, 64);
    EXPECT_EQ(in->spec().nchannels, 3);
    EXPECT_EQ(in->spec().format, OIIO::TypeDesc::UINT8);
  }
  std::ifstream cams(out / "cameras.txt");
  std::string line, last;
  while (std::getline(cams, line))
    if (!line.empty() && line[0] != '#') last = line;
  std::istringstream ls(last);
  std::string id, model;
  double w, h, fx, fy, cx, cy;
  ls >> id >> model >> w >> h >> fx >> fy >> cx >> cy;
  EXPECT_EQ(model, "PINHOLE");
  EXPECT_NEAR(fx, j["fx"].get<double>(), 1e-6 * std::abs(fx));
  EXPECT_NEAR(cy, j["cy"].get<double>(), 1e-6 * (1 + std::abs(cy)));
  // points.ply: binary, float xyz + uchar rgb, one point per processing pixel
  std::ifstream ply(out / "points.ply", std::ios::binary);
  std::string ply_bytes((std::istreambuf_iterator<char>(ply)), {});
  const std::string end = "end_header\n";
  size_t body = ply_bytes.find(end);
  ASSERT_NE(body, std::string::npos);
  const std::string header = ply_bytes.substr(0, body);
  EXPECT_NE(header.find("format binary_little_endian 1.0"), std::string::npos);
  EXPECT_NE(header.find("element vertex 3072"), std::string::npos) << header;
  EXPECT_NE(header.find("property float x"), std::string::npos);
  EXPECT_NE(header.find("property uchar red"), std::string::npos);
  EXPECT_EQ(ply_bytes.size() - body - end.size(), 3072u * 15u);
  float first[3];
  std::memcpy(first, ply_bytes.data() + body + end.size(), 12);
  EXPECT_GE(first[2], 1.0f);  // z = near + (far - near) * d
  EXPECT_LE(first[2], 4.0f);
  // scene.glb: a POINTS mesh with COLOR_0 and the estimated camera
  tinygltf::Model m;
  tinygltf::TinyGLTF loader;
  std::string gerr, gwarn;
  ASSERT_TRUE(loader.LoadBinaryFromFile(&m, &gerr, &gwarn, (out / "scene.glb").string())) << gerr;
  ASSERT_EQ(m.meshes.size(), 1u);
  const auto& prim = m.meshes[0].primitives[0];
  EXPECT_EQ(prim.mode, TINYGLTF_MODE_POINTS);
  ASSERT_TRUE(prim.attributes.count("COLOR_0"));
  EXPECT_EQ(m.accessors[prim.attributes.at("POSITION")].count, 3072u);
  ASSERT_EQ(m.cameras.size(), 1u);
  const double fy_p = j["processing"]["fy"], fx_p = j["processing"]["fx"];
  EXPECT_NEAR(m.cameras[0].perspective.yfov, 2 * std::atan(48 / (2 * fy_p)), 1e-9);
  EXPECT_NEAR(m.cameras[0].perspective.aspectRatio, (64 * fy_p) / (48 * fx_p), 1e-9);
  EXPECT_TRUE(j.contains("depth_to_points"));
  // solve on the written map gives what calibrate reported
  CliRun s = run_cli("solve " + (out / "incident.npy").string() + " --json");
  ASSERT_EQ(s.code, 0) << s.err;
  EXPECT_NEAR(nlohmann::json::parse(s.out)["fx"].get<double>(), j["fx"].get<double>(), 1e-9);
  CliRun se = run_cli("solve " + (out / "incident.exr").string() + " --json");
  EXPECT_NEAR(nlohmann::json::parse(se.out)["fx"].get<double>(), j["fx"].get<double>(), 1e-9);
}

// A letterbox model (diffcalib.json "resize": "letterbox"): the 64x48 image sits
// in a 64x64 canvas; every output is the image's region, and the intrinsics are
// solved there, so `solve` on the written map agrees with calibrate.
TEST_F(CalibrateCli, LetterboxModelWritesTheImagesRegion) {
  fs::path model = dir_ / "letterbox-model";
  fs::create_directories(model);
  for (const char* sub : {"unet", "vae", "scheduler"}) fs::create_directory_symlink(kGolden + sub, model / sub);
  fs::copy_file(kGolden + "empty_text_embed.pt", model / "empty_text_embed.pt");
  std::ifstream pcd(kGolden + "diffcalib_pcd.json");
  nlohmann::json manifest = nlohmann::json::parse(pcd);
  manifest["resize"] = "letterbox";
  std::ofstream(model / "diffcalib.json") << manifest.dump();
  fs::path out = dir_ / "out";
  CliRun r = run_cli("calibrate " + kGolden + "pipeline_image.ppm --model " + model.string() +
                     " --ensemble 2 --steps 2 --json --out " + out.string());
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("64x48 -> 64x64 (letterbox: 64x48 at 0,8)"), std::string::npos) << r.err;
  nlohmann::json j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["processing"]["width"], 64);
  EXPECT_EQ(j["processing"]["height"], 48);
  EXPECT_EQ(j["framing"]["resize"], "letterbox");
  EXPECT_EQ(j["framing"]["canvas"], nlohmann::json::array({64, 64}));
  EXPECT_EQ(j["framing"]["region"], nlohmann::json::array({0, 8, 64, 48}));
  EXPECT_NEAR(j["fx"].get<double>(), j["processing"]["fx"].get<double>(), 1e-9);  // the region is the image's own size
  EXPECT_EQ(io::read_npy((out / "incident.npy").string()).shape, (Shape{48, 64, 3}));
  EXPECT_EQ(io::read_npy((out / "depth.npy").string()).shape, (Shape{48, 64}));
  CliRun s = run_cli("solve " + (out / "incident.npy").string() + " --json");
  ASSERT_EQ(s.code, 0) << s.err;
  EXPECT_NEAR(nlohmann::json::parse(s.out)["fx"].get<double>(), j["fx"].get<double>(), 1e-9);
  EXPECT_NEAR(nlohmann::json::parse(s.out)["cy"].get<double>(), j["cy"].get<double>(), 1e-9);

  manifest["resize"] = "crop";
  std::ofstream(model / "diffcalib.json") << manifest.dump();
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm --model " + model.string() + " --steps 1 --ensemble 1",
                 "resize must be 'squash' or 'letterbox'");
}

TEST_F(CalibrateCli, SharedCameraGivesOneIntrinsicsForAllImages) {
  fs::copy_file(kGolden + "pipeline_image.ppm", dir_ / "a.ppm");
  fs::copy_file(kGolden + "pipeline_image.ppm", dir_ / "b.ppm");
  CliRun r = run_cli("calibrate " + (dir_ / "a.ppm").string() + " " + (dir_ / "b.ppm").string() + " --model " + kGolden +
                     " --processing-res 64x48 --ensemble 2 --steps 2 --quiet --shared --seed 7 --out " + (dir_ / "out").string());
  ASSERT_EQ(r.code, 0) << r.err;
  std::ifstream fa(dir_ / "out/a/intrinsics.json"), fb(dir_ / "out/b/intrinsics.json");
  nlohmann::json a = nlohmann::json::parse(fa), b = nlohmann::json::parse(fb);
  EXPECT_EQ(a["fx"], b["fx"]);
  EXPECT_EQ(a["cy"], b["cy"]);
  EXPECT_TRUE(a["shared"].get<bool>());
}

TEST_F(CalibrateCli, KeepGoingSkipsTheImagesThatFail) {
  fs::copy_file(kGolden + "pipeline_image.ppm", dir_ / "a.ppm");
  std::ofstream(dir_ / "b.png", std::ios::binary) << "not an image";
  fs::copy_file(kGolden + "pipeline_image.ppm", dir_ / "c.ppm");
  const std::string images = (dir_ / "a.ppm").string() + " " + (dir_ / "b.png").string() + " " + (dir_ / "c.ppm").string();
  const std::string args = " --model " + kGolden + " --processing-res 64x48 --ensemble 1 --steps 1 --quiet --out ";
  CliRun r = run_cli("calibrate " + images + args + (dir_ / "out").string() + " --keep-going");
  EXPECT_NE(r.code, 0);
  EXPECT_TRUE(fs::exists(dir_ / "out/a/intrinsics.json"));
  EXPECT_FALSE(fs::exists(dir_ / "out/b/intrinsics.json"));
  EXPECT_TRUE(fs::exists(dir_ / "out/c/intrinsics.json"));  // went on past b
  EXPECT_NE(r.err.find("b.png: skipped: "), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("error: 1 of 3 images failed"), std::string::npos) << r.err;
  EXPECT_EQ(lines_but_warnings(r.err), 2) << r.err;
  // without it the run stops at b
  CliRun s = run_cli("calibrate " + images + args + (dir_ / "out2").string());
  EXPECT_NE(s.code, 0);
  EXPECT_TRUE(fs::exists(dir_ / "out2/a/intrinsics.json"));
  EXPECT_FALSE(fs::exists(dir_ / "out2/c/intrinsics.json"));
  EXPECT_EQ(lines_but_warnings(s.err), 1) << s.err;
  CliRun t = run_cli("calibrate " + images + args + (dir_ / "out3").string() + " --keep-going --shared");
  EXPECT_NE(t.err.find("--keep-going does not apply to --shared"), std::string::npos) << t.err;
}

TEST_F(CalibrateCli, BadInputEndsCleanly) {
  const std::string model = " --model " + kGolden + " --processing-res 64x48 --ensemble 2 --steps 2 --quiet";
  auto write = [&](const std::string& name, const std::string& bytes) {
    std::ofstream((dir_ / name).string(), std::ios::binary) << bytes;
    return (dir_ / name).string();
  };
  expect_refused("calibrate " + (dir_ / "missing.png").string() + model, "no such file");
  expect_refused("calibrate " + write("empty.png", "") + model, "cannot read the image");
  expect_refused("calibrate " + write("random.jpg", std::string(3000, '\x5a')) + model, "cannot read the image");
  expect_refused("calibrate " + write("broken.png", std::string("\x89PNG\r\n\x1a\n", 8) + std::string(200, '\x07')) + model,
                 "cannot read the image");
  std::ifstream ppm(kGolden + "pipeline_image.ppm", std::ios::binary);
  std::string bytes((std::istreambuf_iterator<char>(ppm)), {});
  expect_refused("calibrate " + write("cut.ppm", bytes.substr(0, bytes.size() / 2)) + model, "damaged or truncated");
  // a valid PNG header claiming 100000 x 100000 pixels is refused before decoding
  auto chunk = [](const std::string& type_and_data) {
    uint32_t crc = 0xffffffffu;  // CRC-32 of the chunk type and data
    for (unsigned char ch : type_and_data) {
      crc ^= ch;
      for (int k = 0; k < 8; ++k) crc = (crc >> 1) ^ (0xedb88320u & (0u - (crc & 1u)));
    }
    crc ^= 0xffffffffu;
    uint32_t len = static_cast<uint32_t>(type_and_data.size() - 4);
    std::string c;
    for (int k = 3; k >= 0; --k) c += static_cast<char>((len >> (8 * k)) & 0xff);
    c += type_and_data;
    for (int k = 3; k >= 0; --k) c += static_cast<char>((crc >> (8 * k)) & 0xff);
    return c;
  };
  std::string png = std::string("\x89PNG\r\n\x1a\n", 8) +
                    chunk(std::string("IHDR\0\x01\x86\xa0\0\x01\x86\xa0\x08\x02\0\0\0", 17)) +
                    chunk(std::string("IDAT\x78\x9c\x03\0\0\0\0\x01", 12)) + chunk("IEND");
  expect_refused("calibrate " + write("huge.png", png) + model, "above the limit");
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm" + model + " --noise " + kGolden + "pipeline_pcd_noise.npy",
                 "--noise must be float32 [2, 4, 6, 8]");
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm" + model + " --solver 3dof", "--solver must be 4dof or 1dof");
  // checked before the run starts: one line even without --quiet
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm --model " + kGolden + " --processing-res 64x48 --steps 1000",
                 "use fewer steps");
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm --model " + (dir_ / "nomodel").string(), "model folder not found");
  // a processing size no budget holds is refused by the plan, before the image is
  // framed at that size (one line: not even the image's line comes first)
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm --model " + kGolden +
                     " --processing-res 16384 --max-device-memory 1",
                 "more than the device-memory budget");
  expect_refused("solve " + write("bad.npy", "garbage"), "not a .npy file");
}

// A U-Net whose conv_out bias is NaN: the run must stop with a clear error.
TEST_F(CalibrateCli, NonFiniteNetworkOutputIsAnError) {
  fs::path model = dir_ / "nan-model";
  fs::create_directories(model / "unet");
  for (const char* sub : {"vae", "scheduler"}) fs::create_directory_symlink(kGolden + sub, model / sub);
  fs::copy_file(kGolden + "empty_text_embed.pt", model / "empty_text_embed.pt");
  fs::copy_file(kGolden + "unet/config.json", model / "unet/config.json");
  fs::path st = model / "unet/diffusion_pytorch_model.safetensors";
  fs::copy_file(kGolden + "unet/diffusion_pytorch_model.safetensors", st);
  std::fstream f(st, std::ios::in | std::ios::out | std::ios::binary);
  uint64_t len = 0;
  f.read(reinterpret_cast<char*>(&len), 8);
  std::string header(len, '\0');
  f.read(header.data(), static_cast<std::streamsize>(len));
  uint64_t begin = nlohmann::json::parse(header)["conv_out.bias"]["data_offsets"][0];
  f.seekp(static_cast<std::streamoff>(8 + len + begin));
  f.write("\x00\x7e", 2);  // fp16 NaN
  f.close();
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm --model " + model.string() +
                     " --processing-res 64x48 --ensemble 2 --steps 2 --quiet",
                 "non-finite values in the U-Net");
}

TEST(ImageLoading, ExifOrientationIsApplied) {
  // a 6x4 image whose EXIF says "rotate 90 clockwise to display" (orientation 6)
  const fs::path p = fs::temp_directory_path() / ("diffcalib-exif-" + std::to_string(::getpid()) + ".tif");
  std::vector<float> px(6 * 4 * 3);
  for (int y = 0; y < 4; ++y)
    for (int x = 0; x < 6; ++x) px[(y * 6 + x) * 3] = (x + 10 * y) / 100.0f;
  auto out = OIIO::ImageOutput::create(p.string());
  OIIO::ImageSpec spec(6, 4, 3, OIIO::TypeDesc::FLOAT);
  spec.attribute("Orientation", 6);
  ASSERT_TRUE(out->open(p.string(), spec));
  ASSERT_TRUE(out->write_image(OIIO::TypeDesc::FLOAT, px.data()));
  out->close();
  io::LoadedImage img = io::load_image(p.string(), 1000);
  fs::remove(p);
  EXPECT_EQ(img.orientation, 6);
  ASSERT_EQ(img.width, 4);   // displayed: 4 wide, 6 tall
  ASSERT_EQ(img.height, 6);
  // displayed top-left is the stored bottom-left (x = 0, y = 3)
  EXPECT_FLOAT_EQ(img.rgb.data[0], 0.30f);
  // displayed top-right is the stored top-left
  EXPECT_FLOAT_EQ(img.rgb.data[3], 0.0f);
}

// Every EXIF orientation (1-8) is shown as the EXIF standard says: where the stored
// top-left and top-right pixels land, and every pixel as OpenImageIO's reorient
// places it, except 5 and 7, which Debian 12's OpenImageIO 2.4 swaps (its issue
// #4661, fixed upstream in 2026).
TEST(ImageLoading, EveryExifOrientationIsShownAsTheStandardSays) {
  const fs::path p = fs::temp_directory_path() / ("diffcalib-orient-" + std::to_string(::getpid()) + ".tif");
  const int W = 5, H = 3;
  std::vector<float> px(W * H * 3);
  for (size_t i = 0; i < px.size(); ++i) px[i] = static_cast<float>(i) / static_cast<float>(px.size());
  const float top_left = px[0], top_right = px[(W - 1) * 3];
  // displayed (x, y) of the stored top-left and top-right pixels, per orientation,
  // on the displayed image of size w x h
  auto corners = [](int o, int w, int h) -> std::array<std::pair<int, int>, 2> {
    switch (o) {
      case 2: return {{{w - 1, 0}, {0, 0}}};
      case 3: return {{{w - 1, h - 1}, {0, h - 1}}};
      case 4: return {{{0, h - 1}, {w - 1, h - 1}}};
      case 5: return {{{0, 0}, {0, h - 1}}};
      case 6: return {{{w - 1, 0}, {w - 1, h - 1}}};
      case 7: return {{{w - 1, h - 1}, {w - 1, 0}}};
      case 8: return {{{0, h - 1}, {0, 0}}};
      default: return {{{0, 0}, {w - 1, 0}}};
    }
  };
  for (int o = 1; o <= 8; ++o) {
    auto out = OIIO::ImageOutput::create(p.string());
    OIIO::ImageSpec spec(W, H, 3, OIIO::TypeDesc::FLOAT);
    spec.attribute("Orientation", o);
    ASSERT_TRUE(out->open(p.string(), spec));
    ASSERT_TRUE(out->write_image(OIIO::TypeDesc::FLOAT, px.data()));
    out->close();
    const io::LoadedImage img = io::load_image(p.string(), 1000);
    const int w = static_cast<int>(img.width), h = static_cast<int>(img.height);
    ASSERT_EQ(w, o >= 5 ? H : W) << "orientation " << o;
    ASSERT_EQ(h, o >= 5 ? W : H) << "orientation " << o;
    const auto [tl, tr] = corners(o, w, h);
    EXPECT_EQ(img.rgb.data[static_cast<size_t>(tl.second * w + tl.first)], top_left) << "orientation " << o;
    EXPECT_EQ(img.rgb.data[static_cast<size_t>(tr.second * w + tr.first)], top_right) << "orientation " << o;
    if (o == 5 || o == 7) continue;
    OIIO::ImageBuf stored(spec);  // the same pixels and Orientation, in memory
    stored.set_pixels(OIIO::ROI::All(), OIIO::TypeDesc::FLOAT, px.data());
    const OIIO::ImageBuf shown = OIIO::ImageBufAlgo::reorient(stored);
    std::vector<float> want(static_cast<size_t>(w * h * 3));
    shown.get_pixels(OIIO::ROI(0, w, 0, h, 0, 1, 0, 3), OIIO::TypeDesc::FLOAT, want.data());
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x)
        for (int c = 0; c < 3; ++c)
          EXPECT_EQ(img.rgb.data[static_cast<size_t>((c * h + y) * w + x)], want[static_cast<size_t>((y * w + x) * 3 + c)])
              << "orientation " << o << " at " << x << "," << y;
  }
  fs::remove(p);
}

// Images are bounded by what they decode to, not by their file's size: more
// channels than an image has, or more bytes than 8 a pixel of the limit, are
// refused before decoding; and a photo above about 24 MP is read reduced, box
// averaged as its rows stream in, keeping its own size for the camera.
TEST(ImageLoading, LargeAndOddImagesAreBoundedByWhatTheyDecodeTo) {
  const fs::path dir = fs::temp_directory_path() / ("diffcalib-large-" + std::to_string(::getpid()));
  fs::create_directories(dir);
  auto write = [&](const std::string& name, int w, int h, int ch, OIIO::TypeDesc type, const std::vector<float>& px) {
    auto out = OIIO::ImageOutput::create((dir / name).string());
    OIIO::ImageSpec spec(w, h, ch, type);
    EXPECT_TRUE(out->open((dir / name).string(), spec));
    EXPECT_TRUE(out->write_image(OIIO::TypeDesc::FLOAT, px.data()));
    out->close();
    return (dir / name).string();
  };
  auto refused = [](const std::string& path, uint64_t max_pixels, const std::string& want) {
    try {
      io::load_image(path, max_pixels);
      ADD_FAILURE() << path << " was accepted";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(want), std::string::npos) << e.what();
    }
  };
  refused(write("five.tif", 8, 8, 5, OIIO::TypeDesc::UINT8, std::vector<float>(8 * 8 * 5, 0.5f)), 1000,
          "5 channels; an image has 1 (grey) to 4");
  // 100 x 100 float RGBA: 10,000 pixels within the limit, 160 KB past its 8 bytes a pixel
  refused(write("deep.tif", 100, 100, 4, OIIO::TypeDesc::FLOAT, std::vector<float>(100 * 100 * 4, 0.5f)), 10000,
          "decode to 0.16 MB, above 0.08 MB");
  // 6000 x 4500 = 27 MP: read at half size, each pixel the mean of its 2 x 2 block
  const int W = 6000, H = 4500;
  std::vector<float> px(static_cast<size_t>(W) * H * 3);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x)
      for (int c = 0; c < 3; ++c) px[(static_cast<size_t>(y) * W + x) * 3 + c] = ((x + 2 * y + 50 * c) % 256) / 255.0f;
  const std::string big = write("big.png", W, H, 3, OIIO::TypeDesc::UINT8, px);
  px = {};
  const io::LoadedImage img = io::load_image(big, 100'000'000);
  EXPECT_EQ(img.width, W);
  EXPECT_EQ(img.height, H);
  EXPECT_EQ(img.reduction, 2);
  ASSERT_EQ(img.rgb.shape, (Shape{3, H / 2, W / 2}));
  for (int c = 0; c < 3; ++c)
    for (int y : {0, 1000, H / 2 - 1})
      for (int x : {0, 77, W / 2 - 1}) {
        double mean = 0;
        for (int dy = 0; dy < 2; ++dy)
          for (int dx = 0; dx < 2; ++dx) mean += ((2 * x + dx + 2 * (2 * y + dy) + 50 * c) % 256) / 255.0 / 4;
        EXPECT_NEAR(img.rgb.data[static_cast<size_t>((c * (H / 2) + y) * (W / 2) + x)], mean, 1e-6) << x << "," << y;
      }
  fs::remove_all(dir);
}

// Three processes start on one empty pipeline-cache folder at once: each writes
// its own temporary file and renames it over the cache, so all succeed with the
// same result, no temporary file is left, and the cache that remains loads. A
// corrupt cache file is ignored, not trusted.
TEST_F(CalibrateCli, ProcessesShareOnePipelineCache) {
  const fs::path cache = dir_ / "cache";
  std::string script;
  for (int i = 0; i < 3; ++i)
    script += "DIFFCALIB_CACHE_DIR=" + cache.string() + " " + DIFFCALIB_BINARY + " " +
              golden_args(kGolden, "best", dir_ / ("out" + std::to_string(i))) + " 2>" +
              (dir_ / ("err" + std::to_string(i))).string() + " & ";
  CliRun r = run_command("/bin/sh -c '" + script + "wait'");
  ASSERT_EQ(r.code, 0);
  for (int i = 0; i < 3; ++i) {
    const fs::path out = dir_ / ("out" + std::to_string(i));
    ASSERT_TRUE(fs::exists(out / "intrinsics.json")) << "process " << i;
    EXPECT_EQ(io::read_npy((out / "incident.npy").string()).data, io::read_npy((dir_ / "out0" / "incident.npy").string()).data);
  }
  std::vector<fs::path> files;
  for (const auto& e : fs::directory_iterator(cache)) {
    if (e.path().filename().string().rfind("compiled-kernels-", 0) == 0) {
      // where lavapipe's kernels are known compiled (prewarm::Prewarmer): whole lines, however the processes met
      std::ifstream list(e.path());
      std::string line;
      while (std::getline(list, line))
        EXPECT_TRUE(line.size() == 16 && line.find_first_not_of("0123456789abcdef") == std::string::npos) << line;
      continue;
    }
    files.push_back(e.path());
  }
  ASSERT_EQ(files.size(), 1u) << "one cache file, no temporaries left";
  EXPECT_EQ(files[0].extension(), ".bin");
  EXPECT_GE(fs::file_size(files[0]), 32u);  // at least the Vulkan pipeline-cache header

  std::ofstream(files[0], std::ios::binary | std::ios::trunc) << "garbage, not a pipeline cache";
  r = run_command("DIFFCALIB_CACHE_DIR=" + cache.string() + " " + DIFFCALIB_BINARY + " " +
                  golden_args(kGolden, "best", dir_ / "after"));
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_EQ(io::read_npy((dir_ / "after" / "incident.npy").string()).data, io::read_npy((dir_ / "out0" / "incident.npy").string()).data);
}

// The README's demo: `diffcalib calibrate examples/street.png` with no --model
// uses the shipped model and prints intrinsics for the example (true camera in
// examples/cameras.json). The shipped model is weak (held-out 4-DoF e_f 0.26,
// models/diffcalib-default/README.md; on this image it gives e_f 0.42, e_b 0.04),
// so the bounds are sanity bounds: a missing model, a broken pipeline, solver or
// rescale to the input size (NaN, a focal off by the resize, a principal point
// off the image) fails them; the model's own error does not.
TEST_F(CalibrateCli, DemoCalibratesTheExampleWithTheShippedModel) {
  const fs::path model = kSrc + "/models/diffcalib-default";
  ASSERT_TRUE(fs::exists(model / "unet" / "config.json")) << "the shipped model is missing";
  const fs::path out = dir_ / "demo";
  CliRun r = run_command("env -u DIFFCALIB_MODEL " + std::string(DIFFCALIB_BINARY) + " calibrate " + kSrc +
                         "/examples/street.png --json --quiet --out " + out.string());
  ASSERT_EQ(r.code, 0) << r.err;
  nlohmann::json j = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  std::ifstream f(kSrc + "/examples/cameras.json");
  const nlohmann::json truth = nlohmann::json::parse(f)["street.png"];
  EXPECT_EQ(j["width"], 320);
  EXPECT_EQ(j["height"], 180);
  const double e_f = std::max(std::abs(j["fx"].get<double>() - truth["fx"].get<double>()) / truth["fx"].get<double>(),
                              std::abs(j["fy"].get<double>() - truth["fy"].get<double>()) / truth["fy"].get<double>());
  const double e_b = std::max(2 * std::abs(j["cx"].get<double>() - truth["cx"].get<double>()) / 320,
                              2 * std::abs(j["cy"].get<double>() - truth["cy"].get<double>()) / 180);
  EXPECT_LT(e_f, 0.8) << r.out;
  EXPECT_LT(e_b, 0.15) << r.out;
  EXPECT_TRUE(fs::exists(out / "intrinsics.json"));
  EXPECT_TRUE(fs::exists(out / "points.ply"));
}

// `diffcalib bench --model` prints one JSON object with the performance issue's
// keys; the step time is the true median of the timed steps, and with
// --unet-only the warm-up call is reported apart and left out of it.
TEST(BenchCli, ModelBenchReportsTheContractKeysAndMedians) {
  auto median = [](std::vector<double> v) {
    std::sort(v.begin(), v.end());
    return v.size() % 2 ? v[v.size() / 2] : (v[v.size() / 2 - 1] + v[v.size() / 2]) / 2;
  };
  CliRun r = run_cli("bench --model " + kGolden + " --processing-res 64x48 --ensemble 2 --steps 4 --json");
  ASSERT_EQ(r.code, 0) << r.err;
  nlohmann::json j = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  for (const char* k : {"device", "precision", "vae_encode_ms", "unet_step_ms", "vae_decode_ms", "solve_ms", "total_ms",
                        "peak_device_bytes", "unet_gflop", "unet_gflops_per_s"})
    EXPECT_TRUE(j.contains(k)) << k << " missing from " << r.out;
  ASSERT_EQ(j["unet_steps_ms"].size(), 4u);
  // the process's peak resident memory beside the device's: more than the weights
  // and activations it uploaded, less than this machine has
  EXPECT_GT(j.value("peak_host_bytes", uint64_t{0}), uint64_t{1} << 20) << r.out;
  EXPECT_LT(j.value("peak_host_bytes", uint64_t{0}), uint64_t{1} << 40) << r.out;
  // timings are only comparable on one driver: the JSON names it (lavapipe is Vulkan 1.3)
  EXPECT_NE(j.value("driver", std::string()).find("Mesa"), std::string::npos) << r.out;
  EXPECT_DOUBLE_EQ(j["unet_step_ms"].get<double>(), median(j["unet_steps_ms"].get<std::vector<double>>()));
  EXPECT_GT(j["unet_gflop"].get<double>(), 0);
  // the plan the run took, in words (no budget here: both members in one call)
  EXPECT_NE(j.value("plan", std::string()).find("U-Net 2 of 2 members per call"), std::string::npos) << r.out;
  EXPECT_NE(j.value("plan", std::string()).find("decode whole"), std::string::npos) << r.out;
  EXPECT_NEAR(j["unet_gflops_per_s"].get<double>(), j["unet_gflop"].get<double>() / (j["unet_step_ms"].get<double>() * 1e-3),
              1e-9 * j["unet_gflops_per_s"].get<double>());

  r = run_cli("bench --model " + kGolden + " --processing-res 64x48 --ensemble 2 --steps 3 --unet-only --json");
  ASSERT_EQ(r.code, 0) << r.err;
  j = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  ASSERT_EQ(j["unet_steps_ms"].size(), 3u);
  EXPECT_GT(j["warmup_ms"].get<double>(), 0);
  EXPECT_DOUBLE_EQ(j["unet_step_ms"].get<double>(), median(j["unet_steps_ms"].get<std::vector<double>>()));

  // a single kernel: one JSON object a line, with the same device and driver
  r = run_cli("bench --op gemm --shape 24,16,8 --reps 2 --json");
  ASSERT_EQ(r.code, 0) << r.err;
  j = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  EXPECT_EQ(j["op"], "gemm");
  EXPECT_EQ(j["shape"], nlohmann::json::array({24, 16, 8}));
  EXPECT_DOUBLE_EQ(j["gflop"].get<double>(), 2.0 * 24 * 16 * 8 * 1e-9);
  EXPECT_NE(j.value("driver", std::string()).find("Mesa"), std::string::npos) << r.out;
  EXPECT_FALSE(j.contains("unfused_ms"));

  // the fused projection + GEGLU, timed beside the two ops it replaces; its FLOPs are
  // the projection's (to 2N columns)
  r = run_cli("bench --op geglu --shape 24,16,8 --reps 2 --json");
  ASSERT_EQ(r.code, 0) << r.err;
  j = nlohmann::json::parse(r.out, nullptr, false);
  ASSERT_FALSE(j.is_discarded()) << r.out;
  EXPECT_EQ(j["op"], "geglu");
  EXPECT_DOUBLE_EQ(j["gflop"].get<double>(), 2.0 * 24 * 32 * 8 * 1e-9);
  EXPECT_GT(j["ms"].get<double>(), 0);
  EXPECT_GT(j["unfused_ms"].get<double>(), 0);
}

// `diffcalib info --check` runs each kernel family on the device in fp32 and fp16
// against its CPU reference: on lavapipe all of them match and it exits 0 (a
// kernel broken on purpose made it print DIFFERS and exit 1 with one line).
TEST(InfoCli, CheckComparesEveryKernelFamilyWithItsReference) {
  for (const char* kernels : {"", "DIFFCALIB_KERNELS=gpu "}) {
    CliRun r = run_command(std::string(kernels) + DIFFCALIB_BINARY + " info --check");
    ASSERT_EQ(r.code, 0) << kernels << r.err;
    EXPECT_NE(r.out.find("30 of 30 kernel checks match the CPU reference"), std::string::npos) << r.out;
    size_t ok = 0;
    for (size_t at = r.out.find("  ok\n"); at != std::string::npos; at = r.out.find("  ok\n", at + 1)) ++ok;
    EXPECT_EQ(ok, 30u) << r.out;
    EXPECT_EQ(r.out.find("DIFFERS"), std::string::npos) << r.out;
  }
}

// A model folder whose configs hold values nothing can use ends calibrate and info
// with one line naming the key and the file, never a crash (norm_num_groups 0 was a
// division by zero); an unknown manifest key is a one-line warning, not silence.
TEST_F(CalibrateCli, BrokenConfigsEndWithOneLine) {
  fs::path model = dir_ / "edited-model";
  fs::create_directories(model / "unet");
  fs::create_directories(model / "vae");
  fs::create_directory_symlink(kGolden + "scheduler", model / "scheduler");
  fs::copy_file(kGolden + "empty_text_embed.pt", model / "empty_text_embed.pt");
  for (const char* sub : {"unet", "vae"}) {
    fs::create_symlink(kGolden + sub + "/diffusion_pytorch_model.safetensors",
                       model / sub / "diffusion_pytorch_model.safetensors");
    fs::copy_file(kGolden + sub + "/config.json", model / sub / "config.json");
  }
  const std::string image = kGolden + "pipeline_image.ppm --model " + model.string() + " --steps 1 --ensemble 1";
  auto edit = [&](const std::string& file, const std::string& key, const nlohmann::json& v) {
    std::ifstream in(kGolden + file);
    nlohmann::json j = nlohmann::json::parse(in);
    j[key] = v;
    std::ofstream(model / file) << j.dump();
  };
  edit("unet/config.json", "norm_num_groups", 0);
  expect_refused("calibrate " + image, "unet/config.json: 'norm_num_groups' is 0");
  CliRun info = run_cli("info " + model.string());
  EXPECT_EQ(info.code, 1) << info.err;
  EXPECT_NE(info.err.find("'norm_num_groups'"), std::string::npos) << info.err;
  fs::copy_file(kGolden + "unet/config.json", model / "unet/config.json", fs::copy_options::overwrite_existing);
  edit("vae/config.json", "latent_channels", uint64_t{18446744073709551615u});
  expect_refused("calibrate " + image, "vae/config.json: 'latent_channels' is too large");
  fs::copy_file(kGolden + "vae/config.json", model / "vae/config.json", fs::copy_options::overwrite_existing);

  std::ifstream best(kGolden + "diffcalib.json");
  nlohmann::json manifest = nlohmann::json::parse(best);
  manifest["processing_resolution"] = 64;  // a typo of processing_res
  std::ofstream(model / "diffcalib.json") << manifest.dump();
  CliRun r = run_cli("calibrate " + image + " --processing-res 64x48 --quiet --out " + (dir_ / "typo").string());
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("warning: " + (model / "diffcalib.json").string() + ": unknown key 'processing_resolution' (ignored)"),
            std::string::npos) << r.err;
  EXPECT_EQ(r.err.find("error"), std::string::npos) << r.err;
  std::ofstream(model / "diffcalib.json") << "[1, 2]";
  expect_refused("calibrate " + image, "diffcalib.json: must hold a JSON object");
}

// A map no pinhole camera makes is not a result: one with its y channel flipped
// solves to a negative fy, which `solve` refuses naming the reason. A camera whose
// principal point lies far outside the image is kept, and flagged in the JSON and
// on stderr.
TEST_F(CalibrateCli, ImpossibleCamerasAreRefusedAndOddOnesFlagged) {
  calib::Intrinsics k{80, 80, 32, 24, 64, 48};
  HostTensor map = calib::incident_map(k);
  for (int64_t p = 0; p < 64 * 48; ++p) map.data[static_cast<size_t>(p * 3 + 1)] *= -1;
  std::mt19937 rng(3);  // a little noise, as a network's map has: the exact flip has no line fit at all
  for (float& v : map.data) v += 0.04f * (static_cast<float>(rng()) / 4294967296.0f - 0.5f);
  io::write_npy((dir_ / "flipped.npy").string(), map);
  expect_refused("solve " + (dir_ / "flipped.npy").string(), "a focal length must be positive and finite");
  calib::Intrinsics off{80, 80, 3 * 64, 24, 64, 48};  // cx three widths to the right
  io::write_npy((dir_ / "off.npy").string(), calib::incident_map(off));
  CliRun r = run_cli("solve " + (dir_ / "off.npy").string() + " --json");
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("warning: the principal point"), std::string::npos) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_TRUE(j.contains("warnings")) << r.out;
  EXPECT_NE(j["warnings"][0].get<std::string>().find("beyond its edges"), std::string::npos);
  EXPECT_NEAR(j["cx"].get<double>(), 192, 1);
}

// Two inputs with one file name would write one folder; the run is refused before
// any work, naming both.
TEST_F(CalibrateCli, InputsThatWouldShareAFolderAreRefused) {
  fs::create_directories(dir_ / "a");
  fs::create_directories(dir_ / "b");
  fs::copy_file(kGolden + "pipeline_image.ppm", dir_ / "a/x.ppm");
  fs::copy_file(kGolden + "pipeline_image.ppm", dir_ / "b/x.ppm");
  expect_refused("calibrate " + (dir_ / "a/x.ppm").string() + " " + (dir_ / "b/x.ppm").string() + " --model " + kGolden,
                 "would both write");
}

// --noise with a NaN is refused before the run, as the parameter it is (the run
// used to end in the U-Net's "non-finite values" advising fp32 in an fp32 run).
TEST_F(CalibrateCli, NonFiniteNoiseIsRefused) {
  HostTensor noise = io::read_npy(kGolden + "pipeline_best_noise.npy");
  noise.data[5] = std::nanf("");
  io::write_npy((dir_ / "nan.npy").string(), noise);
  expect_refused("calibrate " + kGolden + "pipeline_image.ppm --model " + kGolden +
                     " --processing-res 64x48 --ensemble 3 --steps 4 --precision fp32 --quiet --noise " +
                     (dir_ / "nan.npy").string(),
                 "--noise holds a value that is not finite");
}

// A JPEG cut in half, or corrupted in its middle, decodes "successfully" (libjpeg
// fills in grey) but is an error, naming the flag that accepts it; with the flag it
// calibrates, with a warning.
TEST_F(CalibrateCli, DamagedJpegsAreRefusedUnlessAccepted) {
  const io::LoadedImage src = io::load_image(kGolden + "pipeline_image.ppm", 1000000);
  HostTensor hwc({src.height, src.width, 3});
  const size_t plane = static_cast<size_t>(src.width * src.height);
  for (size_t p = 0; p < plane; ++p)
    for (size_t c = 0; c < 3; ++c) hwc.data[p * 3 + c] = src.rgb.data[c * plane + p];
  io::write_image((dir_ / "whole.jpg").string(), hwc);
  std::ifstream f(dir_ / "whole.jpg", std::ios::binary);
  const std::string jpeg((std::istreambuf_iterator<char>(f)), {});
  ASSERT_GT(jpeg.size(), 1000u);
  std::ofstream(dir_ / "cut.jpg", std::ios::binary) << jpeg.substr(0, jpeg.size() / 2);
  std::string corrupt = jpeg;  // an end-of-image marker in the middle of the scan
  corrupt[corrupt.size() / 2] = '\xff', corrupt[corrupt.size() / 2 + 1] = '\xd9';
  std::ofstream(dir_ / "corrupt.jpg", std::ios::binary) << corrupt;
  const std::string model = " --model " + kGolden + " --processing-res 64x48 --ensemble 2 --steps 2 --quiet";
  expect_refused("calibrate " + (dir_ / "cut.jpg").string() + model, "damaged or truncated (JPEG error: Premature end");
  expect_refused("calibrate " + (dir_ / "corrupt.jpg").string() + model, "--accept-damaged reads what it can");
  CliRun ok = run_cli("calibrate " + (dir_ / "whole.jpg").string() + model + " --out " + (dir_ / "o1").string());
  EXPECT_EQ(ok.code, 0) << ok.err;
  CliRun r = run_cli("calibrate " + (dir_ / "cut.jpg").string() + model + " --accept-damaged --out " + (dir_ / "o2").string());
  EXPECT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("warning: damaged image read as far as it goes"), std::string::npos) << r.err;
  EXPECT_TRUE(fs::exists(dir_ / "o2/intrinsics.json"));
}
