// stats.hpp: summary statistics of a set of timing samples, used by every bench.
//
// Percentiles are exact (all samples kept, sorted) with linear interpolation between closest
// ranks: p_q = x[floor(h)] + (h - floor(h)) (x[floor(h) + 1] - x[floor(h)]), h = q (n - 1),
// with x sorted ascending and 0-based. This is numpy's default ("linear", Hyndman-Fan type 7);
// p0 = min, p100 = max. An empty input gives all zeros and n = 0.
#pragma once

#include <cstddef>
#include <vector>

namespace anomnovic::bench {

struct Summary {
  double min, p50, p90, p99, max, mean;
  std::size_t n;
};

Summary summarize(std::vector<double> samples);

// The q-quantile (q in [0, 1]) of samples sorted ascending, as described above.
double percentile_sorted(const std::vector<double>& sorted, double q);

}  // namespace anomnovic::bench
