// LatencyHistogram (bench/histogram.hpp), the fixed-bucket histogram of `anomnovic bench dds`:
// bucket edges, and percentiles from known samples against the exact nearest-rank values
// within the stated bucket resolution (exact <= reported <= 10^(1/100) x exact).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

#include "histogram.hpp"

namespace {

using anomnovic::bench::LatencyHistogram;
constexpr double kR = 1.0232929922807541;  // 10^(1/100): a bucket's upper / lower edge

double exact_nearest_rank(std::vector<double> v, double q) {
  std::sort(v.begin(), v.end());
  const auto rank = std::max<std::size_t>(
      1, static_cast<std::size_t>(std::ceil(q * static_cast<double>(v.size()) - 1e-9)));
  return v[rank - 1];
}

TEST(BenchHistogram, BucketEdges) {
  EXPECT_EQ(LatencyHistogram::kBuckets, 802);
  EXPECT_EQ(LatencyHistogram::lower_edge(0), 0.0);
  EXPECT_DOUBLE_EQ(LatencyHistogram::upper_edge(0), 0.001);
  EXPECT_DOUBLE_EQ(LatencyHistogram::lower_edge(1), 0.001);
  EXPECT_NEAR(LatencyHistogram::lower_edge(101), 0.01, 1e-15);  // one decade per 100 buckets
  EXPECT_NEAR(LatencyHistogram::lower_edge(401), 10.0, 1e-12);
  EXPECT_NEAR(LatencyHistogram::lower_edge(800), 1e5 / kR, 1e-7);
  EXPECT_NEAR(LatencyHistogram::upper_edge(800), 1e5, 1e-8);
  EXPECT_TRUE(std::isinf(LatencyHistogram::upper_edge(801)));
  const std::vector<double> e = LatencyHistogram::edges();
  ASSERT_EQ(e.size(), 803u);
  for (std::size_t i = 2; i + 1 < e.size(); ++i) {
    EXPECT_NEAR(e[i] / e[i - 1], kR, 1e-12) << i;  // log-spaced, constant ratio
  }
  // Every bucket's own edges land in it; just below the upper edge too; an edge starts a bucket.
  for (int b = 0; b < LatencyHistogram::kBuckets; ++b) {
    EXPECT_EQ(LatencyHistogram::bucket_of(LatencyHistogram::lower_edge(b)), b) << b;
    if (b + 1 < LatencyHistogram::kBuckets) {
      EXPECT_EQ(LatencyHistogram::bucket_of(std::nextafter(LatencyHistogram::upper_edge(b), 0.0)),
                b)
          << b;
    }
  }
  EXPECT_EQ(LatencyHistogram::bucket_of(0.0), 0);
  EXPECT_EQ(LatencyHistogram::bucket_of(-3.0), 0);
  EXPECT_EQ(LatencyHistogram::bucket_of(0.0009999), 0);
  EXPECT_EQ(LatencyHistogram::bucket_of(1.0), 301);  // 1 ms starts bucket 301
  EXPECT_EQ(LatencyHistogram::bucket_of(0.99999), 300);
  EXPECT_EQ(LatencyHistogram::bucket_of(1e5), 801);
  EXPECT_EQ(LatencyHistogram::bucket_of(1e9), 801);
}

TEST(BenchHistogram, PercentilesOfKnownSamples) {
  // 1, 2, ..., 1000 ms: exact nearest-rank p50 = 500, p90 = 900, p99 = 990, p99.9 = 999.
  LatencyHistogram h;
  std::vector<double> v;
  for (int i = 1; i <= 1000; ++i) {
    h.record(i);
    v.push_back(i);
  }
  EXPECT_EQ(h.count(), 1000u);
  EXPECT_EQ(h.min_ms(), 1.0);
  EXPECT_EQ(h.max_ms(), 1000.0);
  EXPECT_DOUBLE_EQ(h.mean_ms(), 500.5);
  const std::pair<double, double> want[] = {{0.5, 500}, {0.9, 900}, {0.99, 990}, {0.999, 999}};
  for (const auto& [q, x] : want) {
    ASSERT_EQ(exact_nearest_rank(v, q), x);
    const double p = h.percentile(q);
    EXPECT_GE(p, x) << q;
    EXPECT_LE(p, x * kR) << q;
    // And it is exactly the upper edge of x's bucket (capped at the max).
    EXPECT_EQ(p, std::min(1000.0, LatencyHistogram::upper_edge(LatencyHistogram::bucket_of(x))));
  }
  EXPECT_EQ(h.percentile(1.0), 1000.0);  // the exact max
  // One repeated value: every percentile is that value exactly (capped at the max).
  LatencyHistogram one;
  for (int i = 0; i < 10; ++i) one.record(3.7);
  EXPECT_EQ(one.percentile(0.5), 3.7);
  EXPECT_EQ(one.percentile(0.999), 3.7);
  // Overflow: the exact max.
  LatencyHistogram big;
  big.record(2e5);
  big.record(3e5);
  EXPECT_EQ(big.percentile(0.5), 3e5);
  EXPECT_EQ(LatencyHistogram().percentile(0.5), 0.0);
}

TEST(BenchHistogram, RandomSamplesWithinTheBucketBound) {
  std::mt19937 rng(11);
  std::lognormal_distribution<double> d(std::log(20.0), 1.0);  // ms, spans decades
  std::vector<double> v;
  LatencyHistogram h, a, b;
  for (int i = 0; i < 20000; ++i) {
    const double x = d(rng);
    v.push_back(x);
    h.record(x);
    (i % 2 ? a : b).record(x);
  }
  for (double q : {0.5, 0.9, 0.99, 0.999, 1.0}) {
    const double x = exact_nearest_rank(v, q);
    EXPECT_GE(h.percentile(q), x) << q;
    EXPECT_LE(h.percentile(q), x * kR) << q;
  }
  a.merge(b);  // merging the halves gives the same histogram
  EXPECT_EQ(a.counts(), h.counts());
  EXPECT_EQ(a.max_ms(), h.max_ms());
  EXPECT_EQ(a.percentile(0.99), h.percentile(0.99));
  const nlohmann::json j = h.to_json();
  EXPECT_EQ(j["n"], 20000);
  EXPECT_EQ(j["p99_ms"].get<double>(), h.percentile(0.99));
  std::uint64_t total = 0;
  for (const auto& bk : j["buckets"]) total += bk[2].get<std::uint64_t>();
  EXPECT_EQ(total, 20000u);
}

}  // namespace
