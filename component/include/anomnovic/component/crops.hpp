// crops.hpp: anomaly boxes -> dilated, anomaly-centred crops of the full-resolution frame, resized
// and normalised straight into the classifier's input batch (AnomNOVIC §3.4: "slightly dilated
// anomaly-centered crops"; docs/localization.md §Crops).
//
//   auto cropper = Cropper::configure(CropConfig{}, 8, 378);   // allocates, validates
//   int n = cropper->run(rgb, 1920, 1440, boxes, n_boxes, batch);  // per frame: no alloc
//
// Per box:
//  1. The box is clipped to the frame; centre (cx, cy) = box centre.
//  2. Crop side: sw = dilation * (square ? max(w, h) : w), sh = dilation * (square ? max(w, h) :
//     h), rounded to integers >= 1; x0 = round(cx - sw / 2), x1 = x0 + sw (same for y), where
//     round(v) = floor(v + 0.5).
//  3. Frame borders (border): kPadMean keeps the rectangle (still centred on the anomaly) and
//     reads pixels outside the frame as the mean colour round(255 * mean_c); kShift moves it inside
//     the frame when it fits (keeps its size, no longer centred) and clips the axes where it does
//     not; kClip intersects it with the frame (may change the aspect ratio).
//  4. The crop is squash-resized to size x size with PIL's bicubic filter (Keys a = -0.5,
//     support scaled by the shrink factor: antialiased), replicated exactly: separable, horizontal
//     pass first, 22-bit fixed-point coefficients, uint8 rounding between the passes (so the
//     result equals PIL Image.crop(...).resize((size, size), BICUBIC)).
//  5. batch[i][c][y][x] = (v / 255 - mean_c) / std_c (torchvision ToTensor + Normalize, float32).
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "anomnovic/component/localize.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

enum class CropBorder : std::uint8_t { kPadMean = 0, kShift = 1, kClip = 2 };

struct CropConfig {
  float dilation = 1.2f;  // crop side / box side around the box centre (upstream value [?])
  bool square = true;     // crop a square of the longer box side (no squash distortion)
  CropBorder border = CropBorder::kPadMean;  // see step 3 above
  // Classifier normalisation: the OpenAI CLIP mean / std used by DFN5B H/14-378 (models.md §1.8).
  std::array<float, 3> mean = {0.48145466f, 0.4578275f, 0.40821073f};
  std::array<float, 3> std = {0.26862954f, 0.26130258f, 0.27577711f};
  // Largest frame run() accepts (bounds the resize buffers).
  int max_frame_width = 1920;
  int max_frame_height = 1440;
};

// Integer crop rectangle [x0, x1) x [y0, y1) in frame pixels (may extend outside the frame with
// kPadMean).
struct CropRect {
  int x0 = 0, y0 = 0, x1 = 0, y1 = 0;
};

// Steps 1-3 for one box (exposed for tests and for drawing).
CropRect crop_rect(const Box& box, int frame_w, int frame_h, const CropConfig& cfg) noexcept;

class Cropper {
 public:
  // Validates cfg (errors name the field) and preallocates the resize buffers for the worst case
  // (a crop of dilation * max(max_frame_width, max_frame_height) pixels).
  static runtime::Expected<Cropper> configure(const CropConfig& cfg, int max_batch, int size);

  // rgb: interleaved uint8 RGB, w x h, row stride 3 * w. Writes min(n, max_batch) crops into
  // batch [max_batch][3][size][size] (planar, normalised) and returns that count; -1 (nothing
  // written) if w or h is <= 0 or above the configured maximum, or n < 0. No heap allocation.
  int run(const std::uint8_t* rgb, int w, int h, const Box* boxes, int n, float* batch) noexcept;

  int size() const noexcept { return size_; }
  int max_batch() const noexcept { return max_batch_; }
  int max_extent() const noexcept { return max_extent_; }  // longest crop side supported
  const CropConfig& config() const noexcept { return cfg_; }

 private:
  Cropper() = default;
  // PIL precompute_coeffs + normalize_coeffs_8bpc for in_size -> size_; returns ksize.
  int coeffs(int in_size, std::int32_t* kk, int* bounds) noexcept;
  void resize_one(const std::uint8_t* rgb, int w, int h, const CropRect& r, float* out) noexcept;

  CropConfig cfg_;
  int size_ = 0;
  int max_batch_ = 0;
  int max_extent_ = 0;
  int ksize_max_ = 0;
  std::uint8_t pad_[3] = {0, 0, 0};
  std::vector<double> kd_;  // double coefficients of one axis
  std::vector<std::int32_t> kh_, kv_;
  std::vector<int> bh_, bv_;
  std::vector<std::uint8_t> row_;   // one padded source row, max_extent * 3
  std::vector<std::uint8_t> temp_;  // horizontal pass output, max_extent rows x size * 3
};

}  // namespace anomnovic::component
