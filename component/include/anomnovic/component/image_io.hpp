// image_io.hpp: reading images from disk and turning them into a model's input tensor.
// Configure-time / offline code (allocates); the frame path uses preallocated buffers.
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

struct RgbImage {
  int width = 0;
  int height = 0;
  std::vector<std::uint8_t> pixels;  // interleaved RGB, row-major
};

// PNG/JPEG/BMP/PPM... via OpenCV; grey and alpha images are converted to RGB. Errors name the
// file (missing, unreadable, not an image, zero size).
runtime::Expected<RgbImage> read_rgb(const std::string& path);

// Squash-resizes to size x size (area averaging when shrinking, bilinear when enlarging),
// scales to [0, 1] and normalizes per channel: out[c][y][x] = (v / 255 - mean[c]) / std[c].
// `out` holds 3 * size * size floats (planar CHW). Runs SquashPreprocessor (preprocess.hpp),
// the frame pipeline's preprocessing, so offline and streaming inputs are bit-identical.
void to_normalized_chw(const RgbImage& image, int size, const std::array<float, 3>& mean,
                       const std::array<float, 3>& std, float* out);

}  // namespace anomnovic::component
