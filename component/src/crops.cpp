#include "anomnovic/component/crops.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

namespace anomnovic::component {

using runtime::Status;

namespace {

constexpr int kPrecisionBits = 32 - 8 - 2;  // PIL Resample.c PRECISION_BITS
constexpr double kBicubicSupport = 2.0;

// PIL's bicubic_filter (Keys, a = -0.5).
double bicubic(double x) noexcept {
  constexpr double a = -0.5;
  if (x < 0.0) x = -x;
  if (x < 1.0) return ((a + 2.0) * x - (a + 3.0)) * x * x + 1;
  if (x < 2.0) return (((x - 5) * x + 8) * x - 4) * a;
  return 0.0;
}

inline std::uint8_t clip8(std::int32_t in) noexcept {
  const std::int32_t v = in >> kPrecisionBits;  // arithmetic shift, as PIL's lookup index
  return static_cast<std::uint8_t>(v < 0 ? 0 : (v > 255 ? 255 : v));
}

int round_half_up(double v) noexcept { return static_cast<int>(std::floor(v + 0.5)); }

// One axis of crop_rect: side s (>= 1) around centre c, then the border policy within [0, n).
void place(double c, int s, int n, CropBorder border, int& lo, int& hi) noexcept {
  lo = round_half_up(c - s / 2.0);
  hi = lo + s;
  if (border == CropBorder::kShift) {
    if (s <= n) {
      lo = std::clamp(lo, 0, n - s);
      hi = lo + s;
    } else {
      lo = 0, hi = n;
    }
  } else if (border == CropBorder::kClip) {
    lo = std::clamp(lo, 0, n - 1);
    hi = std::clamp(hi, lo + 1, n);
  }
}

}  // namespace

CropRect crop_rect(const Box& box, int frame_w, int frame_h, const CropConfig& cfg) noexcept {
  const double fw = frame_w, fh = frame_h;
  // Clip to the frame (fmin/fmax also map NaN to the frame edge).
  const double bx0 = std::fmin(std::fmax(static_cast<double>(box.x), 0.0), fw);
  const double by0 = std::fmin(std::fmax(static_cast<double>(box.y), 0.0), fh);
  const double bx1 =
      std::fmin(std::fmax(static_cast<double>(box.x) + static_cast<double>(box.w), bx0), fw);
  const double by1 =
      std::fmin(std::fmax(static_cast<double>(box.y) + static_cast<double>(box.h), by0), fh);
  const double bw = bx1 - bx0, bh = by1 - by0;
  const double d = cfg.dilation;
  const double sw = d * (cfg.square ? std::max(bw, bh) : bw);
  const double sh = d * (cfg.square ? std::max(bw, bh) : bh);
  const int iw = std::max(1, round_half_up(sw));
  const int ih = std::max(1, round_half_up(sh));
  CropRect r;
  place((bx0 + bx1) / 2.0, iw, frame_w, cfg.border, r.x0, r.x1);
  place((by0 + by1) / 2.0, ih, frame_h, cfg.border, r.y0, r.y1);
  return r;
}

runtime::Expected<Cropper> Cropper::configure(const CropConfig& cfg, int max_batch, int size) {
  auto bad = [](const std::string& what) {
    return runtime::make_error(Status::kInvalidArgument, what);
  };
  if (max_batch < 1)
    return bad("Cropper: max_batch: expected >= 1, got " + std::to_string(max_batch));
  if (size < 1 || size > 2048) {
    return bad("Cropper: size: expected [1, 2048], got " + std::to_string(size));
  }
  if (!(std::isfinite(cfg.dilation) && cfg.dilation >= 0.25f && cfg.dilation <= 8.0f)) {
    return bad("CropConfig.dilation: expected [0.25, 8], got " + std::to_string(cfg.dilation));
  }
  if (cfg.border != CropBorder::kPadMean && cfg.border != CropBorder::kShift &&
      cfg.border != CropBorder::kClip) {
    return bad("CropConfig.border: expected kPadMean, kShift or kClip, got " +
               std::to_string(static_cast<int>(cfg.border)));
  }
  for (int c = 0; c < 3; ++c) {
    if (!(std::isfinite(cfg.mean[c]) && cfg.mean[c] >= 0.0f && cfg.mean[c] <= 1.0f)) {
      return bad("CropConfig.mean[" + std::to_string(c) + "]: expected [0, 1], got " +
                 std::to_string(cfg.mean[c]));
    }
    if (!(std::isfinite(cfg.std[c]) && cfg.std[c] > 0.0f)) {
      return bad("CropConfig.std[" + std::to_string(c) + "]: expected > 0, got " +
                 std::to_string(cfg.std[c]));
    }
  }
  if (cfg.max_frame_width < 1 || cfg.max_frame_height < 1 || cfg.max_frame_width > 16384 ||
      cfg.max_frame_height > 16384) {
    return bad("CropConfig.max_frame_width/height: expected [1, 16384], got " +
               std::to_string(cfg.max_frame_width) + "x" + std::to_string(cfg.max_frame_height));
  }
  Cropper c;
  c.cfg_ = cfg;
  c.size_ = size;
  c.max_batch_ = max_batch;
  const int longest = std::max(cfg.max_frame_width, cfg.max_frame_height);
  // +2: rounding of the side in crop_rect.
  c.max_extent_ =
      static_cast<int>(std::ceil(std::max(1.0, static_cast<double>(cfg.dilation)) * longest)) + 2;
  const double scale = std::max(1.0, static_cast<double>(c.max_extent_) / size);
  c.ksize_max_ = static_cast<int>(std::ceil(kBicubicSupport * scale)) * 2 + 1;
  const std::size_t kn = static_cast<std::size_t>(size) * c.ksize_max_;
  c.kd_.assign(kn, 0.0);
  c.kh_.assign(kn, 0);
  c.kv_.assign(kn, 0);
  c.bh_.assign(2 * static_cast<std::size_t>(size), 0);
  c.bv_.assign(2 * static_cast<std::size_t>(size), 0);
  c.row_.assign(static_cast<std::size_t>(c.max_extent_) * 3, 0);
  c.temp_.assign(static_cast<std::size_t>(c.max_extent_) * size * 3, 0);
  for (int ch = 0; ch < 3; ++ch) {
    c.pad_[ch] = static_cast<std::uint8_t>(std::lround(255.0 * cfg.mean[ch]));
  }
  return c;
}

int Cropper::coeffs(int in_size, std::int32_t* kk, int* bounds) noexcept {
  // PIL precompute_coeffs with box (0, in_size).
  const double scale = static_cast<double>(in_size) / size_;
  const double filterscale = std::max(scale, 1.0);
  const double support = kBicubicSupport * filterscale;
  const int ksize = static_cast<int>(std::ceil(support)) * 2 + 1;
  for (int xx = 0; xx < size_; ++xx) {
    const double center = (xx + 0.5) * scale;
    const double ss = 1.0 / filterscale;
    int xmin = static_cast<int>(center - support + 0.5);
    if (xmin < 0) xmin = 0;
    int xmax = static_cast<int>(center + support + 0.5);
    if (xmax > in_size) xmax = in_size;
    xmax -= xmin;
    double* k = kd_.data() + static_cast<std::size_t>(xx) * ksize;
    double ww = 0.0;
    int x = 0;
    for (; x < xmax; ++x) {
      const double wgt = bicubic((x + xmin - center + 0.5) * ss);
      k[x] = wgt;
      ww += wgt;
    }
    for (x = 0; x < xmax; ++x) {
      if (ww != 0.0) k[x] /= ww;
    }
    for (; x < ksize; ++x) k[x] = 0;
    bounds[xx * 2 + 0] = xmin;
    bounds[xx * 2 + 1] = xmax;
  }
  // normalize_coeffs_8bpc.
  const std::size_t total = static_cast<std::size_t>(size_) * ksize;
  for (std::size_t i = 0; i < total; ++i) {
    const double v = kd_[i] * (1 << kPrecisionBits);
    kk[i] = static_cast<std::int32_t>(kd_[i] < 0 ? -0.5 + v : 0.5 + v);
  }
  return ksize;
}

void Cropper::resize_one(const std::uint8_t* rgb, int w, int h, const CropRect& r,
                         float* out) noexcept {
  const int cw = r.x1 - r.x0, ch = r.y1 - r.y0;
  const int s = size_;
  const int kh = coeffs(cw, kh_.data(), bh_.data());
  const int kv = coeffs(ch, kv_.data(), bv_.data());
  const int yfirst = bv_[0];
  const int ylast = bv_[2 * (s - 1)] + bv_[2 * (s - 1) + 1];
  const std::int32_t half = 1 << (kPrecisionBits - 1);

  // Horizontal pass over the source rows the vertical pass reads.
  for (int v = yfirst; v < ylast; ++v) {
    const int fy = r.y0 + v;
    std::uint8_t* row = row_.data();
    // Padded source row: frame pixels where inside, the pad colour elsewhere.
    const int in0 = std::clamp(-r.x0, 0, cw);       // first column inside the frame
    const int in1 = std::clamp(w - r.x0, in0, cw);  // end of the inside columns
    const bool row_inside = fy >= 0 && fy < h;
    const int a = row_inside ? in0 : cw, b = row_inside ? in1 : cw;
    for (int u = 0; u < a; ++u) std::memcpy(row + 3 * u, pad_, 3);
    if (b > a) {
      std::memcpy(row + 3 * a, rgb + (static_cast<std::size_t>(fy) * w + r.x0 + a) * 3,
                  static_cast<std::size_t>(b - a) * 3);
    }
    for (int u = b; u < cw; ++u) std::memcpy(row + 3 * u, pad_, 3);

    std::uint8_t* dst = temp_.data() + static_cast<std::size_t>(v - yfirst) * s * 3;
    for (int xx = 0; xx < s; ++xx) {
      const int xmin = bh_[2 * xx], xmax = bh_[2 * xx + 1];
      const std::int32_t* k = kh_.data() + static_cast<std::size_t>(xx) * kh;
      std::int32_t s0 = half, s1 = half, s2 = half;
      const std::uint8_t* src = row + 3 * xmin;
      for (int x = 0; x < xmax; ++x) {
        s0 += src[3 * x + 0] * k[x];
        s1 += src[3 * x + 1] * k[x];
        s2 += src[3 * x + 2] * k[x];
      }
      dst[3 * xx + 0] = clip8(s0);
      dst[3 * xx + 1] = clip8(s1);
      dst[3 * xx + 2] = clip8(s2);
    }
  }

  // Vertical pass and normalisation into planar CHW.
  const std::size_t plane = static_cast<std::size_t>(s) * s;
  const std::size_t tstride = static_cast<std::size_t>(s) * 3;
  for (int yy = 0; yy < s; ++yy) {
    const int ymin = bv_[2 * yy] - yfirst, ymax = bv_[2 * yy + 1];
    const std::int32_t* k = kv_.data() + static_cast<std::size_t>(yy) * kv;
    for (int xx = 0; xx < s; ++xx) {
      std::int32_t acc[3] = {half, half, half};
      const std::uint8_t* src = temp_.data() + static_cast<std::size_t>(ymin) * tstride + 3 * xx;
      for (int y = 0; y < ymax; ++y) {
        const std::uint8_t* p = src + static_cast<std::size_t>(y) * tstride;
        acc[0] += p[0] * k[y];
        acc[1] += p[1] * k[y];
        acc[2] += p[2] * k[y];
      }
      for (int c = 0; c < 3; ++c) {
        const float v = static_cast<float>(clip8(acc[c]));
        out[c * plane + static_cast<std::size_t>(yy) * s + xx] =
            (v / 255.0f - cfg_.mean[c]) / cfg_.std[c];
      }
    }
  }
}

int Cropper::run(const std::uint8_t* rgb, int w, int h, const Box* boxes, int n,
                 float* batch) noexcept {
  if (w <= 0 || h <= 0 || w > cfg_.max_frame_width || h > cfg_.max_frame_height || n < 0) {
    return -1;
  }
  const int count = std::min(n, max_batch_);
  const std::size_t per = static_cast<std::size_t>(3) * size_ * size_;
  for (int i = 0; i < count; ++i) {
    CropRect r = crop_rect(boxes[i], w, h, cfg_);
    // Bound the side by the buffers (only reachable with kPadMean and dilation > 1 rounding).
    r.x1 = std::min(r.x1, r.x0 + max_extent_);
    r.y1 = std::min(r.y1, r.y0 + max_extent_);
    resize_one(rgb, w, h, r, batch + static_cast<std::size_t>(i) * per);
  }
  return count;
}

}  // namespace anomnovic::component
