// Images in and out through OpenImageIO: any format it reads (JPEG, PNG, TIFF,
// EXR, PNM; 8/16-bit/float; grey or RGB; alpha dropped), EXIF orientation
// applied, refused above a pixel limit before any pixel is decoded.
#pragma once
#include <cstdint>
#include <string>

#include "engine/graph/tensor.h"

namespace diffcalib::io {

struct LoadedImage {
  // [3, H, W] in [0, 1], as displayed (orientation applied); for images of more than
  // about 24 MP, [3, ceil(H / reduction), ceil(W / reduction)] (box-averaged)
  HostTensor rgb;
  int64_t width = 0, height = 0;  // the image's own size, as displayed
  int reduction = 1;
  int orientation = 1;       // the EXIF orientation that was applied (1 = none)
  // EXIF focal data when present (0 otherwise)
  double focal_length_mm = 0, focal_length_35mm = 0;
  double focal_plane_x_res = 0, focal_plane_y_res = 0;  // pixels per focal_plane_unit_mm
  double focal_plane_unit_mm = 0;
  // What the decoder said of damage it read past (a cut or corrupted JPEG) when the
  // caller accepted damaged images; empty for an intact one.
  std::string damage;
};

// A damaged image (the decoder reports a cut or corrupted stream, even where it
// could fill in the rest) is an error, unless `accept_damaged`: then it loads, and
// LoadedImage::damage says what was wrong.
LoadedImage load_image(const std::string& path, uint64_t max_pixels, bool accept_damaged = false);
// Antialiased resize of [3, H, W] to [3, out_h, out_w] (Catmull-Rom filter, widened when shrinking).
HostTensor resize_image(const HostTensor& rgb, int64_t out_w, int64_t out_h);
// Reads the raw float channels [H, W, C] of a data image (EXR incident maps): no clamping, no orientation.
HostTensor read_image_data(const std::string& path);
// Writes [H, W, C] floats (C = 1 or 3): EXR as float, PNG as 8 bits (values in [0, 1]).
void write_image(const std::string& path, const HostTensor& hwc);

}  // namespace diffcalib::io
