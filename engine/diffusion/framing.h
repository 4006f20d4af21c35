// How an image meets the processing canvas (diffcalib.json "resize"): squashed to
// fill it, as the reference does (docs/reference.md "Inference" step 1), or letterboxed:
// the aspect ratio kept, the image centred, the rest 0 (grey in [-1, 1]). The
// network sees the whole canvas; the maps that come back are cropped to the
// image's region, so everything after the pipeline (solver, outputs, metrics)
// works on the image as it was resized, whichever way.
#pragma once
#include <cstdint>

#include "engine/graph/tensor.h"

namespace diffcalib::diffusion {

struct Region {
  int64_t x = 0, y = 0, width = 0, height = 0;
  bool covers(int64_t W, int64_t H) const { return x == 0 && y == 0 && width == W && height == H; }
};

// Where an image_w x image_h image lands on a W x H canvas. Letterbox: scaled by
// min(W / image_w, H / image_h), each side rounded half up, centred (the left and
// top margins rounded down); tools/train/train.py's fit_region agrees.
Region fit_region(int64_t image_w, int64_t image_h, int64_t W, int64_t H, bool letterbox);

// [3, h, w] in [0, 1] to the network's input: [3, H, W] in [-1, 1], the image
// resized (io::resize_image) into the region, 0 outside it.
HostTensor frame_image(const HostTensor& rgb, int64_t W, int64_t H, const Region& region);

// The region of a map: [H, W] or [H, W, C] (crop_hwc), [C, H, W] (crop_chw).
HostTensor crop_hwc(const HostTensor& map, const Region& region);
HostTensor crop_chw(const HostTensor& planes, const Region& region);

}  // namespace diffcalib::diffusion
