// histogram.cpp: see histogram.hpp.
#include "histogram.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

namespace anomnovic::bench {

namespace {

// edge[j] = kMinMs * 10^(j / kPerDecade), j = 0 .. kDecades * kPerDecade: bucket i >= 1 is
// [edge[i-1], edge[i]).
const std::array<double, LatencyHistogram::kBuckets - 1>& log_edges() {
  static const auto e = [] {
    std::array<double, LatencyHistogram::kBuckets - 1> a{};
    for (std::size_t j = 0; j < a.size(); ++j) {
      a[j] = LatencyHistogram::kMinMs *
             std::pow(10.0, static_cast<double>(j) / LatencyHistogram::kPerDecade);
    }
    return a;
  }();
  return e;
}

}  // namespace

double LatencyHistogram::lower_edge(int b) noexcept {
  if (b <= 0) return 0.0;
  return log_edges()[static_cast<std::size_t>(std::min(b, kBuckets - 1) - 1)];
}

double LatencyHistogram::upper_edge(int b) noexcept {
  if (b >= kBuckets - 1) return std::numeric_limits<double>::infinity();
  return log_edges()[static_cast<std::size_t>(std::max(b, 0))];
}

int LatencyHistogram::bucket_of(double ms) noexcept {
  const auto& e = log_edges();
  if (!(ms >= e.front())) return 0;  // also NaN and negatives
  if (ms >= e.back()) return kBuckets - 1;
  int b = 1 + static_cast<int>(std::floor(std::log10(ms / kMinMs) * kPerDecade));
  b = std::clamp(b, 1, kBuckets - 2);
  // log10 may land one bucket off next to an edge: fix it against the stored edges.
  while (b > 1 && ms < e[static_cast<std::size_t>(b - 1)]) --b;
  while (b < kBuckets - 2 && ms >= e[static_cast<std::size_t>(b)]) ++b;
  return b;
}

std::vector<double> LatencyHistogram::edges() {
  std::vector<double> v;
  v.reserve(kBuckets + 1);
  for (int b = 0; b < kBuckets; ++b) v.push_back(lower_edge(b));
  v.push_back(std::numeric_limits<double>::infinity());
  return v;
}

void LatencyHistogram::record(double ms) noexcept {
  if (std::isnan(ms)) ms = 0.0;
  ++counts_[static_cast<std::size_t>(bucket_of(ms))];
  if (n_ == 0 || ms < min_) min_ = ms;
  if (n_ == 0 || ms > max_) max_ = ms;
  sum_ += ms;
  ++n_;
}

void LatencyHistogram::clear() noexcept { *this = LatencyHistogram(); }

void LatencyHistogram::merge(const LatencyHistogram& o) noexcept {
  if (o.n_ == 0) return;
  for (int b = 0; b < kBuckets; ++b) counts_[b] += o.counts_[b];
  min_ = n_ ? std::min(min_, o.min_) : o.min_;
  max_ = n_ ? std::max(max_, o.max_) : o.max_;
  sum_ += o.sum_;
  n_ += o.n_;
}

double LatencyHistogram::percentile(double q) const noexcept {
  if (n_ == 0) return 0.0;
  q = std::clamp(q, 0.0, 1.0);
  const auto rank = std::max<std::uint64_t>(
      1, static_cast<std::uint64_t>(std::ceil(q * static_cast<double>(n_) - 1e-9)));
  std::uint64_t cum = 0;
  for (int b = 0; b < kBuckets; ++b) {
    cum += counts_[static_cast<std::size_t>(b)];
    if (cum >= rank) {
      if (b == kBuckets - 1) return max_;
      return std::min(upper_edge(b), max_);
    }
  }
  return max_;
}

nlohmann::json LatencyHistogram::to_json() const {
  nlohmann::json j;
  j["n"] = n_;
  j["min_ms"] = min_ms();
  j["mean_ms"] = mean_ms();
  j["p50_ms"] = percentile(0.50);
  j["p90_ms"] = percentile(0.90);
  j["p99_ms"] = percentile(0.99);
  j["p99_9_ms"] = percentile(0.999);
  j["max_ms"] = max_ms();
  nlohmann::json buckets = nlohmann::json::array();
  for (int b = 0; b < kBuckets; ++b) {
    if (counts_[static_cast<std::size_t>(b)] == 0) continue;
    const double hi = upper_edge(b);
    buckets.push_back({lower_edge(b), std::isinf(hi) ? nlohmann::json(nullptr) : nlohmann::json(hi),
                       counts_[static_cast<std::size_t>(b)]});
  }
  j["buckets"] = std::move(buckets);
  return j;
}

}  // namespace anomnovic::bench
