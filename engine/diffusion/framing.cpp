#include "engine/diffusion/framing.h"

#include <algorithm>
#include <cmath>

#include "engine/error.h"
#include "engine/io/image.h"

namespace diffcalib::diffusion {

Region fit_region(int64_t image_w, int64_t image_h, int64_t W, int64_t H, bool letterbox) {
  check(image_w > 0 && image_h > 0 && W > 0 && H > 0, "fit_region: empty image or canvas");
  if (!letterbox) return {0, 0, W, H};
  const double scale = std::min(static_cast<double>(W) / static_cast<double>(image_w),
                                static_cast<double>(H) / static_cast<double>(image_h));
  auto side = [scale](int64_t n, int64_t limit) {
    return std::clamp(static_cast<int64_t>(std::floor(static_cast<double>(n) * scale + 0.5)), int64_t{1}, limit);
  };
  Region r;
  r.width = side(image_w, W);
  r.height = side(image_h, H);
  r.x = (W - r.width) / 2;
  r.y = (H - r.height) / 2;
  return r;
}

HostTensor frame_image(const HostTensor& rgb, int64_t W, int64_t H, const Region& region) {
  check(rgb.shape.size() == 3 && rgb.shape[0] == 3, "frame_image: expected [3, H, W]");
  check(region.x >= 0 && region.y >= 0 && region.x + region.width <= W && region.y + region.height <= H,
        "frame_image: region outside the canvas");
  const HostTensor inner = io::resize_image(rgb, region.width, region.height);
  HostTensor out({3, H, W}, 0.0f);
  for (int64_t c = 0; c < 3; ++c)
    for (int64_t y = 0; y < region.height; ++y)
      for (int64_t x = 0; x < region.width; ++x)
        out.data[static_cast<size_t>((c * H + region.y + y) * W + region.x + x)] =
            inner.data[static_cast<size_t>((c * region.height + y) * region.width + x)] * 2.0f - 1.0f;
  return out;
}

HostTensor crop_hwc(const HostTensor& map, const Region& region) {
  check(map.shape.size() == 2 || map.shape.size() == 3, "crop_hwc: expected [H, W] or [H, W, C]");
  const int64_t H = map.shape[0], W = map.shape[1], C = map.shape.size() == 3 ? map.shape[2] : 1;
  check(region.x >= 0 && region.y >= 0 && region.x + region.width <= W && region.y + region.height <= H,
        "crop_hwc: region outside the map");
  if (region.covers(W, H)) return map;
  Shape s = map.shape;
  s[0] = region.height, s[1] = region.width;
  HostTensor out(s);
  for (int64_t y = 0; y < region.height; ++y) {
    const float* src = map.data.data() + ((region.y + y) * W + region.x) * C;
    std::copy(src, src + region.width * C, out.data.begin() + y * region.width * C);
  }
  return out;
}

HostTensor crop_chw(const HostTensor& planes, const Region& region) {
  check(planes.shape.size() == 3, "crop_chw: expected [C, H, W]");
  const int64_t C = planes.shape[0], H = planes.shape[1], W = planes.shape[2];
  check(region.x >= 0 && region.y >= 0 && region.x + region.width <= W && region.y + region.height <= H,
        "crop_chw: region outside the planes");
  if (region.covers(W, H)) return planes;
  HostTensor out({C, region.height, region.width});
  for (int64_t c = 0; c < C; ++c)
    for (int64_t y = 0; y < region.height; ++y) {
      const float* src = planes.data.data() + (c * H + region.y + y) * W + region.x;
      std::copy(src, src + region.width, out.data.begin() + (c * region.height + y) * region.width);
    }
  return out;
}

}  // namespace diffcalib::diffusion
