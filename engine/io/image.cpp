#include "engine/io/image.h"

#include <OpenImageIO/imagebuf.h>
#include <OpenImageIO/imagebufalgo.h>
#include <OpenImageIO/imageio.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <utility>
#include <vector>

#include "engine/error.h"

namespace diffcalib::io {

namespace OIIO = OIIO_NAMESPACE;

namespace {

// Images above this many pixels are read at an integer reduction, box-averaged as
// their rows stream in: the network sees at most a few thousand pixels a side, and a
// 200 MP photo then needs a few hundred MB instead of gigabytes.
constexpr uint64_t kWorkingPixels = 24'000'000;

// The stored pixel (x, y) of a W x H image shown at displayed (xd, yd) under EXIF
// orientation `o` (1-8).
std::pair<int64_t, int64_t> stored_pixel(int o, int64_t xd, int64_t yd, int64_t W, int64_t H) {
  switch (o) {
    case 2: return {W - 1 - xd, yd};               // mirrored left-right
    case 3: return {W - 1 - xd, H - 1 - yd};       // rotated 180
    case 4: return {xd, H - 1 - yd};               // mirrored top-bottom
    case 5: return {yd, xd};                       // transposed
    case 6: return {yd, H - 1 - xd};               // to be rotated 90 clockwise
    case 7: return {W - 1 - yd, H - 1 - xd};       // transversed
    case 8: return {W - 1 - yd, xd};               // to be rotated 90 counter-clockwise
    default: return {xd, yd};
  }
}

}  // namespace

LoadedImage load_image(const std::string& path, uint64_t max_pixels, bool accept_damaged) {
  check(std::filesystem::exists(path), path, ": no such file");
  auto in = OIIO::ImageInput::open(path);
  if (!in) {
    std::string why = OIIO::geterror();
    fail(path, ": cannot read the image (", why.empty() ? "unknown format" : why.substr(0, why.find('\n')), ")");
  }
  const OIIO::ImageSpec spec = in->spec();
  check(spec.width > 0 && spec.height > 0 && spec.nchannels > 0, path, ": the image has no pixels");
  const uint64_t pixels = static_cast<uint64_t>(spec.width) * static_cast<uint64_t>(spec.height);
  check_parameter(pixels <= max_pixels, "max_pixels", "exceeded: ", path, ": ", spec.width, "x", spec.height, " is ",
                  pixels / 1000000.0, " MP, above the limit of ", max_pixels / 1000000.0, " MP");
  check(spec.depth <= 1, path, ": volume images are not supported");
  check(spec.nchannels <= 4, path, ": ", spec.nchannels, " channels; an image has 1 (grey) to 4 (RGB and alpha)");
  // what the decoder will produce, whatever the file's size (a few KB of zlib can
  // claim gigabytes): at most 8 bytes a pixel (4 channels of 16 bits)
  const uint64_t decoded = pixels * static_cast<uint64_t>(spec.nchannels) * spec.format.size();
  check_parameter(decoded <= max_pixels * 8, "max_pixels", "exceeded: ", path, ": ", spec.width, "x", spec.height,
                  " pixels of ", spec.nchannels, " ", spec.format.c_str(), " channels decode to ", decoded / 1000000.0,
                  " MB, above ", max_pixels * 8 / 1000000.0, " MB");
  LoadedImage out;
  out.orientation = spec.get_int_attribute("Orientation", 1);
  if (out.orientation < 1 || out.orientation > 8) out.orientation = 1;
  out.focal_length_mm = spec.get_float_attribute("Exif:FocalLength", 0);
  out.focal_length_35mm = spec.get_float_attribute("Exif:FocalLengthIn35mmFilm", 0);
  out.focal_plane_x_res = spec.get_float_attribute("Exif:FocalPlaneXResolution", 0);
  out.focal_plane_y_res = spec.get_float_attribute("Exif:FocalPlaneYResolution", 0);
  int unit = spec.get_int_attribute("Exif:FocalPlaneResolutionUnit", 0);
  out.focal_plane_unit_mm = unit == 2 ? 25.4 : unit == 3 ? 10.0 : unit == 4 ? 1.0 : 0.0;

  // Stored rows in chunks, grey -> RGB, alpha dropped, clamped to [0, 1], and, above
  // kWorkingPixels, averaged over f x f blocks (the last ones smaller).
  const int64_t W = spec.width, H = spec.height, nch = spec.nchannels;
  int64_t f = 1;
  while (static_cast<uint64_t>((W + f - 1) / f) * static_cast<uint64_t>((H + f - 1) / f) > kWorkingPixels) ++f;
  const int64_t w = (W + f - 1) / f, h = (H + f - 1) / f;
  out.reduction = static_cast<int>(f);
  std::vector<float> stored(static_cast<size_t>(3 * w * h), 0.0f);  // [3, h, w], the file's orientation
  const int64_t chunk = f * std::max<int64_t>(1, 64 / f);          // rows a read, whole blocks
  std::vector<float> rows(static_cast<size_t>(chunk * W * nch));
  std::vector<double> sums(static_cast<size_t>(3 * w));
  for (int64_t y0 = 0; y0 < H; y0 += chunk) {
    const int64_t y1 = std::min(H, y0 + chunk);
    if (!in->read_scanlines(0, 0, static_cast<int>(y0), static_cast<int>(y1), 0, 0, static_cast<int>(nch),
                            OIIO::TypeDesc::FLOAT, rows.data())) {
      std::string why = in->geterror();
      fail(path, ": the image is damaged or truncated (", why.substr(0, why.find('\n')), ")");
    }
    for (int64_t by = y0; by < y1; by += f) {  // one output row per block of f rows
      std::fill(sums.begin(), sums.end(), 0.0);
      const int64_t rows_in = std::min(f, y1 - by);
      for (int64_t y = by; y < by + rows_in; ++y)
        for (int64_t x = 0; x < W; ++x)
          for (int64_t c = 0; c < 3; ++c) {
            const float v = rows[static_cast<size_t>(((y - y0) * W + x) * nch + (nch >= 3 ? c : 0))];
            check(std::isfinite(v), path, ": the image holds non-finite values");
            sums[static_cast<size_t>(c * w + x / f)] += std::clamp(v, 0.0f, 1.0f);
          }
      const int64_t oy = by / f;
      for (int64_t ox = 0; ox < w; ++ox) {
        const double n = static_cast<double>(rows_in * (std::min(W, (ox + 1) * f) - ox * f));
        for (int64_t c = 0; c < 3; ++c)
          stored[static_cast<size_t>((c * h + oy) * w + ox)] =
              f == 1 ? static_cast<float>(sums[static_cast<size_t>(c * w + ox)])
                     : static_cast<float>(sums[static_cast<size_t>(c * w + ox)] / n);
      }
    }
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
  // displayed as EXIF orientation says
  const bool swap = out.orientation >= 5;
  out.width = swap ? H : W, out.height = swap ? W : H;
  const int64_t dw = swap ? h : w, dh = swap ? w : h;
  if (out.orientation == 1) {  // most photos: the stored pixels are the displayed ones
    out.rgb = HostTensor({3, h, w}, std::move(stored));
    return out;
  }
  out.rgb = HostTensor({3, dh, dw});
  for (int64_t c = 0; c < 3; ++c)
    for (int64_t yd = 0; yd < dh; ++yd)
      for (int64_t xd = 0; xd < dw; ++xd) {
        const auto [x, y] = stored_pixel(out.orientation, xd, yd, w, h);
        out.rgb.data[static_cast<size_t>((c * dh + yd) * dw + xd)] = stored[static_cast<size_t>((c * h + y) * w + x)];
      }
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
  // the same data gives the same bytes: an empty capture date (OpenEXR writes the time otherwise)
  spec.attribute("DateTime", "");
  check(out->open(tmp, spec), path, ": cannot write (", out->geterror(), ")");
  check(out->write_image(OIIO::TypeDesc::FLOAT, hwc.data.data()), path, ": write failed (", out->geterror(), ")");
  check(out->close(), path, ": write failed");
  std::filesystem::rename(tmp, path);
}

}  // namespace diffcalib::io
