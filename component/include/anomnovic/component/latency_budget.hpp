// latency_budget.hpp: the component's latency budget (docs/component.md, `health.latency_budget_ms`
// and `health.latency_window`): the p99 of the last `window` receive->published latencies held
// against a budget.
//
//   LatencyBudgetMonitor m(/*budget_ms=*/50.0, /*window=*/100);   // allocates the window once
//   m.add(12.5f);            // per frame, on one thread: no allocation, O(window)
//   if (m.over_budget()) ... // DEGRADED
//
// p99 is the nearest-rank 99th percentile of the samples in the window (the last
// min(count, window) added): sorted ascending, the element at 0-based rank ceil(0.99 n) - 1. So
// with n = 100 the p99 is the second largest sample: the state is over budget while at least two
// of the last 100 frames were over budget, and back under it once at most one is (the window is
// the hysteresis: a frame over budget keeps counting until `window` newer frames pushed it out).
// It is evaluated from the first sample on (with n < 100 samples, p99 is the largest). A budget
// <= 0 turns the monitor off: add() only records, over_budget() is always false.
#pragma once

#include <cstdint>
#include <vector>

namespace anomnovic::component {

class LatencyBudgetMonitor {
 public:
  static constexpr int kMaxWindow = 100000;
  // window is clamped to [1, kMaxWindow].
  LatencyBudgetMonitor(double budget_ms, int window);

  // Adds one latency (ms) and re-evaluates; returns over_budget(). No allocation.
  bool add(float latency_ms) noexcept;
  bool over_budget() const noexcept { return over_; }
  bool enabled() const noexcept { return budget_ms_ > 0.0; }
  double budget_ms() const noexcept { return budget_ms_; }
  int window() const noexcept { return static_cast<int>(ring_.size()); }
  int samples() const noexcept;                          // in the window: min(added, window)
  float window_p99_ms() const noexcept { return p99_; }  // of the last add(); 0 before any
  std::uint64_t transitions() const noexcept { return transitions_; }  // OK<->over changes
  void reset() noexcept;  // forget every sample (state back to not over budget)

  // The nearest-rank p99 of v[0..n) (n >= 1), reordering v. No allocation.
  static float nearest_rank_p99(float* v, int n) noexcept;

 private:
  double budget_ms_;
  std::vector<float> ring_, scratch_;
  std::uint64_t added_ = 0;
  std::uint64_t transitions_ = 0;
  float p99_ = 0.0f;
  bool over_ = false;
};

}  // namespace anomnovic::component
