// preprocess.hpp: a camera frame (rgb8 / bgr8 / mono8, any row step) -> the MAE's normalized
// planar input, without heap allocation per frame. The one implementation of the squash
// preprocessing: `to_normalized_chw` (image_io.hpp, used by detect and infer) and the frame
// pipeline (pipeline.hpp) both call it, so offline and streaming inputs are bit-identical.
//
//   auto pre = SquashPreprocessor::configure(224, mean, std, 1920, 1080);   // allocates
//   pre->run(ImageView{w, h, PixelFormat::kRgb8, step, data}, model_input); // no allocation
//
// Resize (frame -> size x size, aspect not kept):
//  - both sides >= size: area averaging, the algorithm of OpenCV's INTER_AREA for non-integer
//    ratios (cv::resize, resizeArea: per-pixel weights = covered fraction of each source pixel,
//    float accumulation, round half to even). Equal to cv::resize(INTER_AREA) bit for bit for
//    non-integer ratios; for exact integer ratios OpenCV takes another code path that rounds
//    halves up, so a pixel can differ by 1/255 there.
//  - otherwise (enlarging): bilinear, pixel centres aligned (OpenCV convention), float weights;
//    within 1/255 of cv::resize(INTER_LINEAR).
// Then each 8-bit value v of channel c becomes (v / 255 - mean[c]) / std[c] (RGB channel order;
// bgr8 is swapped, mono8 is replicated to the three channels like cv::imread(IMREAD_COLOR)).
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <string_view>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

enum class PixelFormat : std::uint8_t { kRgb8 = 0, kBgr8 = 1, kMono8 = 2 };

// "rgb8", "bgr8", "mono8" (sensor_msgs/image_encodings names) -> format; false otherwise.
bool parse_pixel_format(std::string_view encoding, PixelFormat* out) noexcept;
const char* to_string(PixelFormat format) noexcept;
int channels(PixelFormat format) noexcept;

// A frame in memory: `height` rows of `step` bytes, each starting with width * channels bytes.
struct ImageView {
  int width = 0;
  int height = 0;
  PixelFormat format = PixelFormat::kRgb8;
  std::size_t step = 0;
  const std::uint8_t* data = nullptr;
};

class SquashPreprocessor {
 public:
  // size: the model's input side; frames up to max_width x max_height are accepted by run().
  // Errors name the argument and its value.
  static runtime::Expected<SquashPreprocessor> configure(int size, const std::array<float, 3>& mean,
                                                         const std::array<float, 3>& std,
                                                         int max_width, int max_height);

  // Writes 3 * size * size floats (planar RGB) to `out`. Returns false (nothing written) if the
  // view is empty, larger than the configured maximum, or its step is below width * channels.
  // No heap allocation, lock or throw (tables are rebuilt in place when the frame size changes).
  bool run(const ImageView& image, float* out) noexcept;

  // The 8-bit size x size x channels result of the last run() (before normalisation).
  const std::uint8_t* resized() const noexcept { return resized_.data(); }
  int size() const noexcept { return size_; }
  int max_width() const noexcept { return max_w_; }
  int max_height() const noexcept { return max_h_; }

 private:
  struct Tap {
    int di;  // destination index (pixel * channels)
    int si;  // source index (pixel * channels)
    float alpha;
  };
  SquashPreprocessor() = default;
  void build_tables(int width, int height, int cn) noexcept;
  void resize_area(const ImageView& image, int cn) noexcept;
  void resize_linear(const ImageView& image, int cn) noexcept;

  int size_ = 0;
  int max_w_ = 0;
  int max_h_ = 0;
  float lut_[3][256] = {};  // (v / 255 - mean[c]) / std[c]
  // Tables of the current frame geometry.
  int tab_w_ = -1, tab_h_ = -1, tab_cn_ = -1;
  bool area_ = true;
  std::vector<Tap> xtab_, ytab_;
  int n_xtab_ = 0, n_ytab_ = 0;
  std::vector<int> lin_x0_, lin_y0_;  // bilinear: left / top source index
  std::vector<float> lin_fx_, lin_fy_;
  std::vector<float> buf_, sum_;       // one destination row (size * channels)
  std::vector<float> row0_, row1_;     // bilinear: horizontally interpolated source rows
  std::vector<std::uint8_t> resized_;  // size * size * channels
};

}  // namespace anomnovic::component
