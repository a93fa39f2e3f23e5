// latency_budget.cpp: see latency_budget.hpp.
#include "anomnovic/component/latency_budget.hpp"

#include <algorithm>

namespace anomnovic::component {

LatencyBudgetMonitor::LatencyBudgetMonitor(double budget_ms, int window)
    : budget_ms_(budget_ms),
      ring_(static_cast<std::size_t>(std::clamp(window, 1, kMaxWindow)), 0.0f),
      scratch_(ring_.size(), 0.0f) {}

int LatencyBudgetMonitor::samples() const noexcept {
  return static_cast<int>(std::min<std::uint64_t>(added_, ring_.size()));
}

float LatencyBudgetMonitor::nearest_rank_p99(float* v, int n) noexcept {
  // rank ceil(0.99 n) - 1, in integers: ceil(99 n / 100) - 1.
  const int k = static_cast<int>((99LL * n + 99) / 100) - 1;
  std::nth_element(v, v + k, v + n);
  return v[k];
}

bool LatencyBudgetMonitor::add(float latency_ms) noexcept {
  ring_[added_ % ring_.size()] = latency_ms;
  ++added_;
  const int n = samples();
  std::copy_n(ring_.begin(), n, scratch_.begin());
  p99_ = nearest_rank_p99(scratch_.data(), n);
  const bool over = enabled() && static_cast<double>(p99_) > budget_ms_;
  if (over != over_) ++transitions_;
  over_ = over;
  return over_;
}

void LatencyBudgetMonitor::reset() noexcept {
  added_ = 0;
  p99_ = 0.0f;
  over_ = false;
  std::fill(ring_.begin(), ring_.end(), 0.0f);
}

}  // namespace anomnovic::component
