// preprocess.cpp: see preprocess.hpp. The area tables and the accumulation order follow
// OpenCV 4.x imgproc/src/resize.cpp (computeResizeAreaTab, ResizeArea_Invoker), so that the
// result equals cv::resize(INTER_AREA) for non-integer ratios.
#include "anomnovic/component/preprocess.hpp"

#include <algorithm>
#include <cmath>
#include <string>

namespace anomnovic::component {

using runtime::Status;

bool parse_pixel_format(std::string_view encoding, PixelFormat* out) noexcept {
  if (encoding == "rgb8") {
    *out = PixelFormat::kRgb8;
  } else if (encoding == "bgr8") {
    *out = PixelFormat::kBgr8;
  } else if (encoding == "mono8") {
    *out = PixelFormat::kMono8;
  } else {
    return false;
  }
  return true;
}

const char* to_string(PixelFormat format) noexcept {
  switch (format) {
    case PixelFormat::kRgb8:
      return "rgb8";
    case PixelFormat::kBgr8:
      return "bgr8";
    case PixelFormat::kMono8:
      return "mono8";
  }
  return "?";
}

int channels(PixelFormat format) noexcept { return format == PixelFormat::kMono8 ? 1 : 3; }

runtime::Expected<SquashPreprocessor> SquashPreprocessor::configure(
    int size, const std::array<float, 3>& mean, const std::array<float, 3>& stdv, int max_width,
    int max_height) {
  if (size < 1) {
    return runtime::make_error(Status::kInvalidArgument,
                               "preprocess: size: expected >= 1, got " + std::to_string(size));
  }
  if (max_width < 1 || max_height < 1) {
    return runtime::make_error(Status::kInvalidArgument,
                               "preprocess: max frame size: expected >= 1 x 1, got " +
                                   std::to_string(max_width) + " x " + std::to_string(max_height));
  }
  for (int c = 0; c < 3; ++c) {
    if (!(stdv[static_cast<std::size_t>(c)] > 0.0f)) {
      return runtime::make_error(Status::kInvalidArgument,
                                 "preprocess: std[" + std::to_string(c) + "]: expected > 0");
    }
  }
  SquashPreprocessor p;
  p.size_ = size;
  p.max_w_ = max_width;
  p.max_h_ = max_height;
  for (int c = 0; c < 3; ++c) {
    for (int v = 0; v < 256; ++v) {
      p.lut_[c][v] = (static_cast<float>(v) / 255.0f - mean[static_cast<std::size_t>(c)]) /
                     stdv[static_cast<std::size_t>(c)];
    }
  }
  const std::size_t row = static_cast<std::size_t>(size) * 3;
  p.xtab_.resize(static_cast<std::size_t>(max_width) * 2 + 2);
  p.ytab_.resize(static_cast<std::size_t>(max_height) * 2 + 2);
  p.lin_x0_.resize(static_cast<std::size_t>(size));
  p.lin_y0_.resize(static_cast<std::size_t>(size));
  p.lin_fx_.resize(static_cast<std::size_t>(size));
  p.lin_fy_.resize(static_cast<std::size_t>(size));
  p.buf_.resize(row);
  p.sum_.resize(row);
  p.row0_.resize(row);
  p.row1_.resize(row);
  p.resized_.resize(row * static_cast<std::size_t>(size));
  return p;
}

namespace {

// OpenCV's computeResizeAreaTab: the source pixels each destination pixel covers, with the
// covered fraction / cell width as weight. Returns the number of taps (<= 2 * ssize).
template <class Tap>
int area_tab(int ssize, int dsize, int cn, double scale, Tap* tab) noexcept {
  int k = 0;
  for (int dx = 0; dx < dsize; ++dx) {
    const double fsx1 = dx * scale;
    const double fsx2 = fsx1 + scale;
    const double cell = std::min(scale, ssize - fsx1);
    int sx1 = static_cast<int>(std::ceil(fsx1));
    int sx2 = static_cast<int>(std::floor(fsx2));
    sx2 = std::min(sx2, ssize - 1);
    sx1 = std::min(sx1, sx2);
    if (sx1 - fsx1 > 1e-3) {
      tab[k++] = {dx * cn, (sx1 - 1) * cn, static_cast<float>((sx1 - fsx1) / cell)};
    }
    for (int sx = sx1; sx < sx2; ++sx) {
      tab[k++] = {dx * cn, sx * cn, static_cast<float>(1.0 / cell)};
    }
    if (fsx2 - sx2 > 1e-3) {
      tab[k++] = {dx * cn, sx2 * cn,
                  static_cast<float>(std::min(std::min(fsx2 - sx2, 1.0), cell) / cell)};
    }
  }
  return k;
}

// OpenCV's bilinear source coordinate: centres aligned, clamped at both borders.
void linear_coord(int dx, double scale, int ssize, int* s0, float* f) noexcept {
  float fx = static_cast<float>((dx + 0.5) * scale - 0.5);
  int sx = static_cast<int>(std::floor(fx));
  fx -= static_cast<float>(sx);
  if (sx < 0) {
    fx = 0.0f;
    sx = 0;
  }
  if (sx >= ssize - 1) {
    fx = 0.0f;
    sx = ssize - 1;
  }
  *s0 = sx;
  *f = fx;
}

inline std::uint8_t round_u8(float v) noexcept {
  const long r = std::lrint(v);  // round half to even, like OpenCV's cvRound
  return static_cast<std::uint8_t>(r < 0 ? 0 : (r > 255 ? 255 : r));
}

}  // namespace

void SquashPreprocessor::build_tables(int width, int height, int cn) noexcept {
  tab_w_ = width;
  tab_h_ = height;
  tab_cn_ = cn;
  area_ = width >= size_ && height >= size_;
  if (area_) {
    n_xtab_ = area_tab(width, size_, cn, static_cast<double>(width) / size_, xtab_.data());
    n_ytab_ = area_tab(height, size_, 1, static_cast<double>(height) / size_, ytab_.data());
  } else {
    for (int d = 0; d < size_; ++d) {
      linear_coord(d, static_cast<double>(width) / size_, width, &lin_x0_[d], &lin_fx_[d]);
      linear_coord(d, static_cast<double>(height) / size_, height, &lin_y0_[d], &lin_fy_[d]);
    }
  }
}

void SquashPreprocessor::resize_area(const ImageView& image, int cn) noexcept {
  const int dw = size_ * cn;
  float* buf = buf_.data();
  float* sum = sum_.data();
  std::fill(sum, sum + dw, 0.0f);
  int prev_dy = ytab_[0].di;
  for (int j = 0; j < n_ytab_; ++j) {
    const float beta = ytab_[j].alpha;
    const int dy = ytab_[j].di;
    const std::uint8_t* s = image.data + static_cast<std::size_t>(ytab_[j].si) * image.step;
    std::fill(buf, buf + dw, 0.0f);
    if (cn == 1) {
      for (int k = 0; k < n_xtab_; ++k) {
        buf[xtab_[k].di] += s[xtab_[k].si] * xtab_[k].alpha;
      }
    } else {
      for (int k = 0; k < n_xtab_; ++k) {
        const int si = xtab_[k].si;
        const int di = xtab_[k].di;
        const float alpha = xtab_[k].alpha;
        const float t0 = buf[di] + s[si] * alpha;
        const float t1 = buf[di + 1] + s[si + 1] * alpha;
        const float t2 = buf[di + 2] + s[si + 2] * alpha;
        buf[di] = t0;
        buf[di + 1] = t1;
        buf[di + 2] = t2;
      }
    }
    if (dy != prev_dy) {
      std::uint8_t* d = resized_.data() + static_cast<std::size_t>(prev_dy) * dw;
      for (int x = 0; x < dw; ++x) {
        d[x] = round_u8(sum[x]);
        sum[x] = beta * buf[x];
      }
      prev_dy = dy;
    } else {
      for (int x = 0; x < dw; ++x) sum[x] += beta * buf[x];
    }
  }
  std::uint8_t* d = resized_.data() + static_cast<std::size_t>(prev_dy) * dw;
  for (int x = 0; x < dw; ++x) d[x] = round_u8(sum[x]);
}

void SquashPreprocessor::resize_linear(const ImageView& image, int cn) noexcept {
  const int dw = size_ * cn;
  const int last_x = image.width - 1;
  auto hrow = [&](int sy, float* out) {
    const std::uint8_t* s = image.data + static_cast<std::size_t>(sy) * image.step;
    for (int dx = 0; dx < size_; ++dx) {
      const int x0 = lin_x0_[dx];
      const int x1 = std::min(x0 + 1, last_x);
      const float fx = lin_fx_[dx];
      for (int c = 0; c < cn; ++c) {
        out[dx * cn + c] = s[x0 * cn + c] * (1.0f - fx) + s[x1 * cn + c] * fx;
      }
    }
  };
  int have0 = -1, have1 = -1;
  for (int dy = 0; dy < size_; ++dy) {
    const int y0 = lin_y0_[dy];
    const int y1 = std::min(y0 + 1, image.height - 1);
    if (have0 != y0) {
      if (have1 == y0) {
        std::swap(row0_, row1_);
        have0 = y0;
        have1 = -1;
      } else {
        hrow(y0, row0_.data());
        have0 = y0;
      }
    }
    if (have1 != y1) {
      hrow(y1, row1_.data());
      have1 = y1;
    }
    const float fy = lin_fy_[dy];
    std::uint8_t* d = resized_.data() + static_cast<std::size_t>(dy) * dw;
    for (int x = 0; x < dw; ++x) d[x] = round_u8(row0_[x] * (1.0f - fy) + row1_[x] * fy);
  }
}

bool SquashPreprocessor::run(const ImageView& image, float* out) noexcept {
  const int cn = channels(image.format);
  if (image.width < 1 || image.height < 1 || image.data == nullptr) return false;
  if (image.width > max_w_ || image.height > max_h_) return false;
  if (image.step < static_cast<std::size_t>(image.width) * cn) return false;
  if (image.width != tab_w_ || image.height != tab_h_ || cn != tab_cn_) {
    build_tables(image.width, image.height, cn);
  }
  if (area_) {
    resize_area(image, cn);
  } else {
    resize_linear(image, cn);
  }
  const std::size_t plane = static_cast<std::size_t>(size_) * size_;
  const std::uint8_t* r = resized_.data();
  float* o0 = out;
  float* o1 = out + plane;
  float* o2 = out + 2 * plane;
  if (image.format == PixelFormat::kMono8) {
    for (std::size_t i = 0; i < plane; ++i) {
      o0[i] = lut_[0][r[i]];
      o1[i] = lut_[1][r[i]];
      o2[i] = lut_[2][r[i]];
    }
  } else {
    const int c0 = image.format == PixelFormat::kBgr8 ? 2 : 0;  // byte holding R
    const int c2 = 2 - c0;                                      // byte holding B
    for (std::size_t i = 0; i < plane; ++i) {
      o0[i] = lut_[0][r[i * 3 + c0]];
      o1[i] = lut_[1][r[i * 3 + 1]];
      o2[i] = lut_[2][r[i * 3 + c2]];
    }
  }
  return true;
}

}  // namespace anomnovic::component
