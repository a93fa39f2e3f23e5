// LatencyBudgetMonitor (component/latency_budget.hpp): the nearest-rank p99 of the last `window`
// samples against the budget, on synthetic samples: OK -> DEGRADED -> OK on recovery, the exact
// p99 against a sorted copy, the off state, and no heap call per sample.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <deque>
#include <random>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/component/latency_budget.hpp"

namespace {

using anomnovic::component::LatencyBudgetMonitor;

// Reference: sorted copy, rank ceil(0.99 n) - 1.
float reference_p99(const std::deque<float>& w) {
  std::vector<float> v(w.begin(), w.end());
  std::sort(v.begin(), v.end());
  const auto k = static_cast<std::size_t>(std::ceil(0.99 * static_cast<double>(v.size()))) - 1;
  return v[k];
}

TEST(LatencyBudget, DegradedWhileP99OverBudgetThenOkOnRecovery) {
  LatencyBudgetMonitor m(50.0, 100);
  for (int i = 0; i < 100; ++i) EXPECT_FALSE(m.add(10.0f)) << i;
  EXPECT_FLOAT_EQ(m.window_p99_ms(), 10.0f);
  // One slow frame in 100 is the 1 % the p99 leaves out: still OK.
  EXPECT_FALSE(m.add(80.0f));
  EXPECT_FLOAT_EQ(m.window_p99_ms(), 10.0f);
  // A second one: the p99 (second largest of 100) is now 80 ms > 50 ms.
  EXPECT_TRUE(m.add(90.0f));
  EXPECT_FLOAT_EQ(m.window_p99_ms(), 80.0f);
  EXPECT_TRUE(m.over_budget());
  EXPECT_EQ(m.transitions(), 1u);
  // Fast frames again: over budget until the first slow frame left the window (99 frames
  // after the first slow one was added, the window holds only the second one).
  int fast = 0;
  while (m.over_budget()) {
    m.add(12.0f);
    ++fast;
    ASSERT_LT(fast, 200);
  }
  EXPECT_EQ(fast, 99);  // window 100: the 80 ms sample drops out with the 99th newer fast sample
  EXPECT_FLOAT_EQ(m.window_p99_ms(), 12.0f);
  EXPECT_EQ(m.transitions(), 2u);
  // Exactly at the budget is within it.
  LatencyBudgetMonitor at(10.0, 10);
  EXPECT_FALSE(at.add(10.0f));
  EXPECT_TRUE(at.add(10.001f));
}

TEST(LatencyBudget, P99IsNearestRankOverTheLastWindowSamples) {
  std::mt19937 rng(7);
  std::lognormal_distribution<float> d(1.0f, 0.8f);
  for (int window : {1, 7, 100, 250}) {
    LatencyBudgetMonitor m(5.0, window);
    std::deque<float> w;
    for (int i = 0; i < 1000; ++i) {
      const float x = d(rng);
      w.push_back(x);
      if (static_cast<int>(w.size()) > window) w.pop_front();
      const bool over = m.add(x);
      const float want = reference_p99(w);
      ASSERT_EQ(m.window_p99_ms(), want) << "window " << window << " sample " << i;
      ASSERT_EQ(over, want > 5.0f);
      ASSERT_EQ(m.samples(), static_cast<int>(w.size()));
    }
  }
  // n = 100: rank 99 of 100 (the second largest); n = 10: rank 10 (the largest).
  std::vector<float> v(100);
  for (int i = 0; i < 100; ++i) v[static_cast<std::size_t>(i)] = static_cast<float>(99 - i);
  EXPECT_EQ(LatencyBudgetMonitor::nearest_rank_p99(v.data(), 100), 98.0f);
  for (int i = 0; i < 100; ++i) v[static_cast<std::size_t>(i)] = static_cast<float>(99 - i);
  EXPECT_EQ(LatencyBudgetMonitor::nearest_rank_p99(v.data(), 10), 99.0f);  // the first 10 only
}

TEST(LatencyBudget, ZeroBudgetIsOffAndResetForgets) {
  LatencyBudgetMonitor off(0.0, 10);
  EXPECT_FALSE(off.enabled());
  for (int i = 0; i < 20; ++i) EXPECT_FALSE(off.add(1e6f));
  EXPECT_EQ(off.window_p99_ms(), 1e6f);  // still measured
  LatencyBudgetMonitor m(1.0, 10);
  EXPECT_TRUE(m.add(5.0f));
  m.reset();
  EXPECT_FALSE(m.over_budget());
  EXPECT_EQ(m.samples(), 0);
  EXPECT_FALSE(m.add(0.5f));
  EXPECT_EQ(LatencyBudgetMonitor(1.0, 0).window(), 1);  // clamped
}

TEST(LatencyBudget, AddMakesNoHeapCall) {
  LatencyBudgetMonitor m(20.0, 1000);
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> d(0.0f, 40.0f);
  std::vector<float> xs(5000);
  for (float& x : xs) x = d(rng);
  anomnovic::testing::AllocCounter counter;
  int over = 0;
  for (float x : xs) over += m.add(x) ? 1 : 0;
  EXPECT_EQ(counter.allocations(), 0u);
  EXPECT_GT(over, 0);
}

}  // namespace
