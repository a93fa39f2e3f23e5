// histogram.hpp: the fixed-bucket latency histogram of `anomnovic bench dds` (bench/README.md).
//
// Buckets (milliseconds), kBuckets = 802 of them, fixed at compile time:
//   bucket 0                     [0, 0.001)                      underflow (below 1 us)
//   bucket i, 1 <= i <= 800      [0.001 * 10^((i-1)/100), 0.001 * 10^(i/100))
//                                log-spaced, 100 per decade, 1 us .. 100 s; each bucket's upper
//                                edge is r = 10^(1/100) = 1.02329 x its lower edge
//   bucket 801                   [100000, +inf)                  overflow
// Edges are computed once as 0.001 * 10^(j/100); a sample equal to an edge goes to the bucket
// that edge starts. Count, exact min, exact max and the sum are kept beside the buckets.
//
// Percentiles are read from the buckets: p_q is the upper edge of the bucket holding the
// nearest-rank sample (rank ceil(q n), 1-based), capped at the exact max; the overflow bucket
// gives the exact max. So, with x the exact nearest-rank sample:
//   x <= p_q <= r x  (at most 2.33 % high) for 1 us <= x < 100 s,
//   x <= p_q <= 1 us below 1 us, and p_q = max above 100 s; p100 = max exactly.
// record() is allocation-free and O(1) (one log10 and a one-step edge fix-up).
#pragma once

#include <array>
#include <cstdint>
#include <nlohmann/json.hpp>
#include <vector>

namespace anomnovic::bench {

class LatencyHistogram {
 public:
  static constexpr double kMinMs = 0.001;
  static constexpr int kPerDecade = 100;
  static constexpr int kDecades = 8;
  static constexpr int kBuckets = kDecades * kPerDecade + 2;

  void record(double ms) noexcept;
  void clear() noexcept;
  void merge(const LatencyHistogram& other) noexcept;

  std::uint64_t count() const noexcept { return n_; }
  double min_ms() const noexcept { return n_ ? min_ : 0.0; }
  double max_ms() const noexcept { return n_ ? max_ : 0.0; }
  double mean_ms() const noexcept { return n_ ? sum_ / static_cast<double>(n_) : 0.0; }
  // q in (0, 1]; 0 when empty.
  double percentile(double q) const noexcept;
  const std::array<std::uint64_t, kBuckets>& counts() const noexcept { return counts_; }

  static int bucket_of(double ms) noexcept;
  static double lower_edge(int bucket) noexcept;  // bucket 0: 0
  static double upper_edge(int bucket) noexcept;  // bucket kBuckets - 1: +inf
  // All kBuckets + 1 edges, ascending, the last +inf (for plot_histogram_buckets).
  static std::vector<double> edges();

  // {"n", "min_ms", "mean_ms", "p50_ms", "p90_ms", "p99_ms", "p99_9_ms", "max_ms",
  //  "buckets": [[lower_edge_ms, upper_edge_ms or null (inf), count], ...] (non-empty ones)}.
  nlohmann::json to_json() const;

 private:
  std::array<std::uint64_t, kBuckets> counts_{};
  std::uint64_t n_ = 0;
  double min_ = 0.0, max_ = 0.0, sum_ = 0.0;
};

}  // namespace anomnovic::bench
