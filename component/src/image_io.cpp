#include "anomnovic/component/image_io.hpp"

#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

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
  cv::Mat src(image.height, image.width, CV_8UC3, const_cast<std::uint8_t*>(image.pixels.data()));
  cv::Mat resized;
  const bool shrink = image.width >= size && image.height >= size;
  cv::resize(src, resized, cv::Size(size, size), 0, 0, shrink ? cv::INTER_AREA : cv::INTER_LINEAR);
  const std::size_t plane = static_cast<std::size_t>(size) * size;
  for (int y = 0; y < size; ++y) {
    const std::uint8_t* row = resized.ptr<std::uint8_t>(y);
    for (int x = 0; x < size; ++x) {
      for (int c = 0; c < 3; ++c) {
        out[c * plane + static_cast<std::size_t>(y) * size + x] =
            (static_cast<float>(row[x * 3 + c]) / 255.0f - mean[c]) / stdv[c];
      }
    }
  }
}

}  // namespace anomnovic::component
