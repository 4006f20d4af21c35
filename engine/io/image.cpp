#include "engine/io/image.h"

#include <OpenImageIO/imagebuf.h>
#include <OpenImageIO/imagebufalgo.h>
#include <OpenImageIO/imageio.h>
#include <unistd.h>

#include <atomic>
#include <filesystem>

#include "engine/error.h"

namespace diffcalib::io {

namespace OIIO = OIIO_NAMESPACE;

LoadedImage load_image(const std::string& path, uint64_t max_pixels, bool accept_damaged) {
  check(std::filesystem::exists(path), path, ": no such file");
  auto in = OIIO::ImageInput::open(path);
  if (!in) {
    std::string why = OIIO::geterror();
    fail(path, ": cannot read the image (", why.empty() ? "unknown format" : why.substr(0, why.find('\n')), ")");
  }
  const OIIO::ImageSpec& spec = in->spec();
  check(spec.width > 0 && spec.height > 0 && spec.nchannels > 0, path, ": the image has no pixels");
  const uint64_t pixels = static_cast<uint64_t>(spec.width) * static_cast<uint64_t>(spec.height);
  check_parameter(pixels <= max_pixels, "max_pixels", "exceeded: ", path, ": ", spec.width, "x", spec.height, " is ",
                  pixels / 1000000.0, " MP, above the limit of ", max_pixels / 1000000.0, " MP");
  check(spec.depth <= 1, path, ": volume images are not supported");
  LoadedImage out;
  out.orientation = spec.get_int_attribute("Orientation", 1);
  out.focal_length_mm = spec.get_float_attribute("Exif:FocalLength", 0);
  out.focal_length_35mm = spec.get_float_attribute("Exif:FocalLengthIn35mmFilm", 0);
  out.focal_plane_x_res = spec.get_float_attribute("Exif:FocalPlaneXResolution", 0);
  out.focal_plane_y_res = spec.get_float_attribute("Exif:FocalPlaneYResolution", 0);
  int unit = spec.get_int_attribute("Exif:FocalPlaneResolutionUnit", 0);
  out.focal_plane_unit_mm = unit == 2 ? 25.4 : unit == 3 ? 10.0 : unit == 4 ? 1.0 : 0.0;

  const int nch = spec.nchannels;
  std::vector<float> px(static_cast<size_t>(pixels) * static_cast<size_t>(nch));
  if (!in->read_image(0, 0, 0, nch, OIIO::TypeDesc::FLOAT, px.data())) {
    std::string why = in->geterror();
    fail(path, ": the image is damaged or truncated (", why.substr(0, why.find('\n')), ")");
  }
  // Decoders that fill in what they could not read (libjpeg: grey after a cut, or
  // after corrupt data) still leave their complaint
  if (std::string why = in->geterror(); !why.empty()) {
    why = why.substr(0, why.find('\n'));
    check_parameter(accept_damaged, "accept_damaged", "reads what it can of ", path,
                    ", which is damaged or truncated (", why, ")");
    out.damage = why;
  }
  in->close();
  // grey -> RGB, alpha and extra channels dropped
  OIIO::ImageSpec rgb_spec(spec.width, spec.height, 3, OIIO::TypeDesc::FLOAT);
  OIIO::ImageBuf buf(rgb_spec);
  std::vector<float> rgb(static_cast<size_t>(pixels) * 3);
  for (uint64_t i = 0; i < pixels; ++i)
    for (int c = 0; c < 3; ++c) {
      float v = px[i * nch + static_cast<uint64_t>(nch >= 3 ? c : 0)];
      check(std::isfinite(v), path, ": the image holds non-finite values");
      rgb[i * 3 + static_cast<uint64_t>(c)] = std::clamp(v, 0.0f, 1.0f);
    }
  buf.set_pixels(OIIO::ROI::All(), OIIO::TypeDesc::FLOAT, rgb.data());
  if (out.orientation != 1) {
    buf.specmod().attribute("Orientation", out.orientation);
    OIIO::ImageBuf upright = OIIO::ImageBufAlgo::reorient(buf);
    check(!upright.has_error(), path, ": cannot apply the EXIF orientation");
    buf = std::move(upright);
  }
  const int W = buf.spec().width, H = buf.spec().height;
  out.width = W, out.height = H;
  std::vector<float> hwc(static_cast<size_t>(W) * H * 3);
  buf.get_pixels(OIIO::ROI(0, W, 0, H, 0, 1, 0, 3), OIIO::TypeDesc::FLOAT, hwc.data());
  out.rgb = HostTensor({3, H, W});
  const size_t plane = static_cast<size_t>(W) * H;
  for (size_t p = 0; p < plane; ++p)
    for (size_t c = 0; c < 3; ++c) out.rgb.data[c * plane + p] = hwc[p * 3 + c];
  return out;
}

HostTensor resize_image(const HostTensor& rgb, int64_t out_w, int64_t out_h) {
  const int64_t H = rgb.shape[1], W = rgb.shape[2];
  if (W == out_w && H == out_h) return rgb;  // no resampling at the processing size
  const size_t plane = static_cast<size_t>(W * H);
  std::vector<float> hwc(plane * 3);
  for (size_t p = 0; p < plane; ++p)
    for (size_t c = 0; c < 3; ++c) hwc[p * 3 + c] = rgb.data[c * plane + p];
  OIIO::ImageBuf src(OIIO::ImageSpec(static_cast<int>(W), static_cast<int>(H), 3, OIIO::TypeDesc::FLOAT), hwc.data());
  OIIO::ImageBuf dst(OIIO::ImageSpec(static_cast<int>(out_w), static_cast<int>(out_h), 3, OIIO::TypeDesc::FLOAT));
  check(OIIO::ImageBufAlgo::resize(dst, src, "catmull-rom"), "resize: ", dst.geterror());
  std::vector<float> out_hwc(static_cast<size_t>(out_w * out_h * 3));
  dst.get_pixels(OIIO::ROI::All(), OIIO::TypeDesc::FLOAT, out_hwc.data());
  HostTensor out({3, out_h, out_w});
  const size_t oplane = static_cast<size_t>(out_w * out_h);
  for (size_t p = 0; p < oplane; ++p)
    for (size_t c = 0; c < 3; ++c) out.data[c * oplane + p] = std::clamp(out_hwc[p * 3 + c], 0.0f, 1.0f);
  return out;
}

HostTensor read_image_data(const std::string& path) {
  auto in = OIIO::ImageInput::open(path);
  check(in != nullptr, path, ": cannot read (", OIIO::geterror().substr(0, 200), ")");
  const OIIO::ImageSpec& spec = in->spec();
  check(spec.width > 0 && spec.height > 0 && static_cast<uint64_t>(spec.width) * spec.height <= (1ull << 28), path,
        ": unsupported size");
  HostTensor t({spec.height, spec.width, spec.nchannels});
  check(in->read_image(0, 0, 0, spec.nchannels, OIIO::TypeDesc::FLOAT, t.data.data()), path, ": damaged image");
  return t;
}

void write_image(const std::string& path, const HostTensor& hwc) {
  check(hwc.shape.size() == 3 && (hwc.shape[2] == 1 || hwc.shape[2] == 3), "write_image: [H, W, 1|3] expected");
  const int H = static_cast<int>(hwc.shape[0]), W = static_cast<int>(hwc.shape[1]), C = static_cast<int>(hwc.shape[2]);
  const bool exr = path.size() > 4 && path.substr(path.size() - 4) == ".exr";
  // write under a temporary name with the same extension, then rename
  std::filesystem::path p(path);
  // (the process and a per-process count: threads may write into one folder)
  static std::atomic<uint64_t> writes{0};
  std::string name = ".";
  name += p.stem().string();
  name += ".tmp" + std::to_string(::getpid()) + "-" + std::to_string(writes++) + p.extension().string();
  const std::string tmp = (p.parent_path() / name).string();
  auto out = OIIO::ImageOutput::create(path);
  check(out != nullptr, path, ": no writer for this format");
  OIIO::ImageSpec spec(W, H, C, exr ? OIIO::TypeDesc::FLOAT : OIIO::TypeDesc::UINT8);
  if (exr) spec.attribute("compression", "zip");
  check(out->open(tmp, spec), path, ": cannot write (", out->geterror(), ")");
  check(out->write_image(OIIO::TypeDesc::FLOAT, hwc.data.data()), path, ": write failed (", out->geterror(), ")");
  check(out->close(), path, ": write failed");
  std::filesystem::rename(tmp, path);
}

}  // namespace diffcalib::io
