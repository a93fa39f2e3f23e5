// fit_logistic (the localizer's learned score, `anomnovic-train localize`) against closed-form
// maximum-likelihood solutions and a known generating model.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "anomnovic/training/logistic_fit.hpp"

namespace anomnovic::training {
namespace {

double logit(double p) { return std::log(p / (1.0 - p)); }

// One binary feature, no penalty: the MLE reproduces the two groups' mean labels, so bias =
// logit(mean y | x = 0) and weight = logit(mean y | x = 1) - bias. Soft labels work the same.
TEST(LogisticFit, BinaryFeatureMatchesTheClosedForm) {
  std::vector<float> x;
  std::vector<double> y;
  // x = 0: labels 1, 0, 0, 0.5 (mean 0.375); x = 1: 1, 1, 0, 1, 0.25 (mean 0.65).
  for (double v : {1.0, 0.0, 0.0, 0.5}) x.push_back(0.0f), y.push_back(v);
  for (double v : {1.0, 1.0, 0.0, 1.0, 0.25}) x.push_back(1.0f), y.push_back(v);
  const LogisticFit f = fit_logistic(x, 1, y, 0.0);
  ASSERT_TRUE(f.converged);
  EXPECT_NEAR(f.bias, logit(0.375), 1e-6);
  EXPECT_NEAR(f.weight[0], logit(0.65) - logit(0.375), 1e-6);
}

// A constant feature carries nothing: weight 0, and the bias is the logit of the mean label.
TEST(LogisticFit, ConstantFeatureGetsNoWeight) {
  const std::vector<float> x = {2.0f, 3.0f, 2.0f, 3.0f, 2.0f, 3.0f, 2.0f, 3.0f};  // rows of (2, 3)
  const std::vector<double> y = {1, 0, 0, 0};
  const LogisticFit f = fit_logistic(x, 2, y, 0.0);
  ASSERT_TRUE(f.converged);
  EXPECT_EQ(f.weight[0], 0.0);
  EXPECT_EQ(f.weight[1], 0.0);
  EXPECT_NEAR(f.bias, logit(0.25), 1e-6);
}

// Labels drawn from a known model over three correlated features: the fit recovers it.
TEST(LogisticFit, RecoversAGeneratingModel) {
  std::mt19937 rng(5);
  std::normal_distribution<double> g(0.0, 1.0);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const double w[3] = {1.5, -2.0, 0.5}, b = -0.7;
  std::vector<float> x;
  std::vector<double> y;
  for (int i = 0; i < 20000; ++i) {
    const double a = g(rng), c = 0.5 * a + g(rng), d = 3.0 + 2.0 * g(rng);
    x.push_back(float(a)), x.push_back(float(c)), x.push_back(float(d));
    const double p = 1.0 / (1.0 + std::exp(-(b + w[0] * a + w[1] * c + w[2] * d)));
    y.push_back(u(rng) < p ? 1.0 : 0.0);
  }
  const LogisticFit f = fit_logistic(x, 3, y, 0.0);
  ASSERT_TRUE(f.converged);
  EXPECT_LT(f.iterations, 20);  // Newton: a handful of steps
  for (int j = 0; j < 3; ++j) EXPECT_NEAR(f.weight[j], w[j], 0.1) << j;
  EXPECT_NEAR(f.bias, b, 0.15);
  // The L2 penalty (on standardised weights) shrinks them towards 0.
  const LogisticFit shrunk = fit_logistic(x, 3, y, 20000.0);
  for (int j = 0; j < 3; ++j) EXPECT_LT(std::abs(shrunk.weight[j]), std::abs(f.weight[j])) << j;
}

TEST(LogisticFit, EmptyInputGivesZeros) {
  const LogisticFit f = fit_logistic({}, 4, {}, 1.0);
  EXPECT_EQ(f.weight, std::vector<double>(4, 0.0));
  EXPECT_EQ(f.bias, 0.0);
}

}  // namespace
}  // namespace anomnovic::training
