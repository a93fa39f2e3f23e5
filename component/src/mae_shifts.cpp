#include "anomnovic/component/mae_shifts.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

namespace anomnovic::component {

using runtime::Status;

namespace {
constexpr float kMaxLogit = 16.0f;

float sigmoid(float x) noexcept { return 1.0f / (1.0f + std::exp(-x)); }
}  // namespace

runtime::Expected<MaeShifts> MaeShifts::configure(const runtime::MaeConfig& config, int per_axis,
                                                  double zoom) {
  const int p = config.patch_size;
  if (per_axis < 1 || per_axis > p || p % per_axis != 0) {
    return runtime::make_error(Status::kInvalidArgument,
                               "mae_shifts: expected a divisor of the patch size " +
                                   std::to_string(p) + " (1 = no ensemble), got " +
                                   std::to_string(per_axis));
  }
  if (!(std::isfinite(zoom) && zoom >= 1.0 && zoom <= 4.0)) {
    return runtime::make_error(Status::kInvalidArgument,
                               "mae_zoom: expected [1, 4], got " + std::to_string(zoom));
  }
  if (config.out_channels != 5) {
    return runtime::make_error(Status::kShapeMismatch,
                               "mae_shifts: expected a 5-channel MAE (RGB, table, anomaly), got " +
                                   std::to_string(config.out_channels) + " channels");
  }
  MaeShifts m;
  m.k_ = per_axis;
  m.s_ = config.image_size;
  m.r_ = std::max(static_cast<int>(std::lround(config.image_size * zoom)), m.s_);
  m.in_ch_ = config.in_channels;
  m.out_ch_ = config.out_channels;
  const int s = m.s_, r = m.r_;
  const int step = p / per_axis;
  // Window origins along one axis: n evenly spaced from 0 to R - S.
  const int n = (r - s + s - 1) / s + 1;
  std::vector<int> base;
  for (int t = 0; t < n; ++t)
    base.push_back(n == 1 ? 0 : static_cast<int>(std::lround(double(t) * (r - s) / (n - 1))));
  std::vector<int> axis;
  for (int b : base) {
    for (int i = 0; i < per_axis; ++i) axis.push_back(b - i * step);
  }
  for (int oy : axis) {
    for (int ox : axis) m.origins_.push_back({ox, oy});
  }
  if (m.origins_.size() > 1) {
    const std::size_t plane = static_cast<std::size_t>(r) * r;
    m.acc_.assign(plane * m.out_ch_, 0.0f);
    std::vector<int> cover(static_cast<std::size_t>(r), 0);  // per axis
    for (int o : axis) {
      for (int x = std::max(o, 0); x < std::min(o + s, r); ++x) ++cover[x];
    }
    m.inv_count_.assign(plane, 0.0f);
    for (int y = 0; y < r; ++y) {
      for (int x = 0; x < r; ++x) {
        m.inv_count_[static_cast<std::size_t>(y) * r + x] = 1.0f / float(cover[x] * cover[y]);
      }
    }
  }
  return m;
}

void MaeShifts::run(runtime::MaeModel& model, const float* in) noexcept {
  const int s = s_, r = r_;
  const std::size_t splane = static_cast<std::size_t>(s) * s;
  const std::size_t rplane = static_cast<std::size_t>(r) * r;
  const std::size_t in_item = splane * in_ch_;
  const std::size_t out_item = splane * out_ch_;
  float* dst = model.input();
  if (origins_.size() == 1) {
    if (dst != in) std::memcpy(dst, in, in_item * sizeof(float));
    model.run(1);
    out_ptr_ = model.output();
    return;
  }
  for (std::size_t b = 0; b < origins_.size(); ++b) {
    const Origin o = origins_[b];
    float* item = dst + b * in_item;
    if (item == in) continue;  // R = S, origin (0, 0): the caller wrote the input into item 0
    for (int c = 0; c < in_ch_; ++c) {
      const float* src = in + c * rplane;
      float* out = item + c * splane;
      // Columns [xa, xb) of the window read the map directly; the others replicate an edge.
      const int xa = std::clamp(-o.x, 0, s), xb = std::clamp(r - o.x, xa, s);
      for (int y = 0; y < s; ++y) {
        const float* row = src + static_cast<std::size_t>(std::clamp(o.y + y, 0, r - 1)) * r;
        float* orow = out + static_cast<std::size_t>(y) * s;
        for (int x = 0; x < xa; ++x) orow[x] = row[0];
        std::memcpy(orow + xa, row + o.x + xa, static_cast<std::size_t>(xb - xa) * sizeof(float));
        for (int x = xb; x < s; ++x) orow[x] = row[r - 1];
      }
    }
  }
  model.run(batch());
  std::fill(acc_.begin(), acc_.end(), 0.0f);
  const float* out = model.output();
  for (std::size_t b = 0; b < origins_.size(); ++b) {
    const Origin o = origins_[b];
    const float* item = out + b * out_item;
    // Window pixels (x, y) with map pixel (o.x + x, o.y + y) inside the map.
    const int x0 = std::max(-o.x, 0), x1 = std::min(r - o.x, s);
    const int y0 = std::max(-o.y, 0), y1 = std::min(r - o.y, s);
    for (int c = 0; c < out_ch_; ++c) {
      const bool prob = c >= 3;
      const float* src = item + c * splane;
      float* a = acc_.data() + c * rplane;
      for (int y = y0; y < y1; ++y) {
        const float* row = src + static_cast<std::size_t>(y) * s;
        float* arow = a + static_cast<std::size_t>(o.y + y) * r + o.x;
        if (prob) {
          for (int x = x0; x < x1; ++x) arow[x] += sigmoid(row[x]);
        } else {
          for (int x = x0; x < x1; ++x) arow[x] += row[x];
        }
      }
    }
  }
  const float lo = sigmoid(-kMaxLogit), hi = sigmoid(kMaxLogit);
  for (int c = 0; c < out_ch_; ++c) {
    float* a = acc_.data() + c * rplane;
    const bool prob = c >= 3;
    for (std::size_t p = 0; p < rplane; ++p) {
      const float m = a[p] * inv_count_[p];
      if (prob) {
        const float q = std::clamp(m, lo, hi);
        a[p] = std::clamp(std::log(q / (1.0f - q)), -kMaxLogit, kMaxLogit);
      } else {
        a[p] = m;
      }
    }
  }
  out_ptr_ = acc_.data();
}

runtime::Expected<MaeWithShifts> load_mae_with_shifts(const std::string& dir,
                                                      runtime::WorkerPool& pool,
                                                      runtime::MaeOptions options, int per_axis,
                                                      double zoom) {
  auto config = runtime::parse_mae_config(dir + "/config.json");
  if (!config) return config.error();
  auto shifts = MaeShifts::configure(*config, per_axis, zoom);
  if (!shifts) return shifts.error();
  options.max_batch = shifts->batch();
  auto model = runtime::MaeModel::load(dir, pool, options);
  if (!model) return model.error();
  return MaeWithShifts{std::move(*model), std::move(*shifts)};
}

}  // namespace anomnovic::component
