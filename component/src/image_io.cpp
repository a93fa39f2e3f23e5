#include "anomnovic/component/image_io.hpp"

#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "anomnovic/component/preprocess.hpp"

namespace anomnovic::component {

using runtime::Status;

runtime::Expected<RgbImage> read_rgb(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) {
    return runtime::make_error(Status::kIoError, path + ": no such file");
  }
  cv::Mat bgr;
  try {
    bgr = cv::imread(path, cv::IMREAD_COLOR);
  } catch (const cv::Exception& e) {
    return runtime::make_error(Status::kParseError, path + ": cannot decode image: " + e.what());
  }
  if (bgr.empty()) {
    return runtime::make_error(Status::kParseError,
                               path + ": not a readable image (unknown format or corrupt data)");
  }
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  RgbImage out;
  out.width = rgb.cols;
  out.height = rgb.rows;
  out.pixels.resize(static_cast<std::size_t>(rgb.cols) * rgb.rows * 3);
  for (int y = 0; y < rgb.rows; ++y) {
    const std::uint8_t* row = rgb.ptr<std::uint8_t>(y);
    std::copy(row, row + rgb.cols * 3,
              out.pixels.data() + static_cast<std::size_t>(y) * rgb.cols * 3);
  }
  return out;
}

void to_normalized_chw(const RgbImage& image, int size, const std::array<float, 3>& mean,
                       const std::array<float, 3>& stdv, float* out) {
  // The frame pipeline's preprocessor (preprocess.hpp), so offline and streaming agree.
  auto pre = SquashPreprocessor::configure(size, mean, stdv, image.width, image.height);
  const ImageView view{image.width, image.height, PixelFormat::kRgb8,
                       static_cast<std::size_t>(image.width) * 3, image.pixels.data()};
  if (!pre || !pre->run(view, out)) {
    std::fill(out, out + static_cast<std::size_t>(3) * size * size, 0.0f);
  }
}

}  // namespace anomnovic::component
