// fit_trees (the localizer's learned pool score, `anomnovic-train localize`): the converted
// trees score rows as XGBoost itself predicts them, the fit is deterministic, and bad input is
// an error.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "anomnovic/training/tree_fit.hpp"

namespace anomnovic::training {
namespace {

namespace ld = component::localize_detail;

// n rows of k features (uniform, some repeated values so that splits tie), soft labels from a
// non-linear function of the first three plus noise.
void make_data(int n, int k, unsigned seed, std::vector<float>* x, std::vector<double>* y) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  std::normal_distribution<double> noise(0.0, 0.3);
  x->clear(), y->clear();
  for (int i = 0; i < n; ++i) {
    for (int j = 0; j < k; ++j) x->push_back(j == 3 ? std::round(4 * u(rng)) / 4 : u(rng));
    const float* r = x->data() + static_cast<std::size_t>(i) * k;
    const double z = 2.0 * r[0] * r[1] - std::abs(r[2]) + 0.5 * r[3] + noise(rng);
    y->push_back(std::clamp(0.5 + 0.4 * std::tanh(z), 0.0, 1.0));
  }
}

TEST(TreeFit, ConvertedTreesReproduceXgboostPredictions) {
  const int k = 6;
  std::vector<float> x, test_x;
  std::vector<double> y, test_y;
  make_data(2000, k, 1, &x, &y);
  make_data(500, k, 2, &test_x, &test_y);
  TreeFitParams p;
  p.rounds = 60;
  p.max_depth = 4;
  p.eta = 0.1;
  auto m = fit_trees(x, k, y, p);
  ASSERT_TRUE(m) << m.error().message;
  EXPECT_EQ(m->features, k);
  EXPECT_EQ(m->tree_start.size(), 60u);
  EXPECT_GT(m->nodes.size(), 60u * 3);  // real splits, not stumps of one leaf
  auto ref = fit_and_predict_with_xgboost(x, k, y, p, test_x);
  ASSERT_TRUE(ref) << ref.error().message;
  ASSERT_EQ(ref->size(), 500u);
  double max_diff = 0.0, spread = 0.0;
  for (std::size_t i = 0; i < 500; ++i) {
    const float s = ld::pool_model_score(*m, test_x.data() + i * k);
    max_diff = std::max(max_diff, std::abs(static_cast<double>(s) - (*ref)[i]));
    spread = std::max(spread, std::abs((*ref)[i] - 0.5));
  }
  EXPECT_LT(max_diff, 1e-6);
  EXPECT_GT(spread, 0.2);  // the model learned something
  // The fit's rows themselves (values exactly at split thresholds included) agree too.
  auto ref_train = fit_and_predict_with_xgboost(x, k, y, p, x);
  ASSERT_TRUE(ref_train);
  for (std::size_t i = 0; i < 2000; i += 7)
    EXPECT_NEAR(ld::pool_model_score(*m, x.data() + i * k), (*ref_train)[i], 1e-6) << i;
}

// The box refinement's regression trees (reg:squarederror): tree_margin() of the converted
// trees is XGBoost's prediction, which fits a smooth target from its features.
TEST(TreeFit, RegressionTreesReproduceXgboostPredictions) {
  const int k = 5;
  std::vector<float> x, test_x;
  std::vector<double> unused;
  make_data(2000, k, 4, &x, &unused);
  make_data(400, k, 5, &test_x, &unused);
  auto target = [](const float* r) { return 0.3 * r[0] - 0.2 * r[1] * r[2]; };
  std::vector<double> y;
  for (std::size_t i = 0; i < 2000; ++i) y.push_back(target(x.data() + i * k));
  TreeFitParams p;
  p.objective = TreeObjective::kSquaredError;
  p.rounds = 80;
  p.max_depth = 4;
  p.eta = 0.1;
  auto m = fit_trees(x, k, y, p);
  ASSERT_TRUE(m) << m.error().message;
  EXPECT_EQ(m->base_margin, 0.0f);  // base_score 0: the margin is the prediction
  auto ref = fit_and_predict_with_xgboost(x, k, y, p, test_x);
  ASSERT_TRUE(ref) << ref.error().message;
  ASSERT_EQ(ref->size(), 400u);
  double max_diff = 0.0, err = 0.0, var = 0.0;
  for (std::size_t i = 0; i < 400; ++i) {
    const float* r = test_x.data() + i * k;
    const float v = ld::tree_margin(*m, r);
    max_diff = std::max(max_diff, std::abs(static_cast<double>(v) - (*ref)[i]));
    err += (v - target(r)) * (v - target(r));
    var += target(r) * target(r);
  }
  EXPECT_LT(max_diff, 1e-6);
  EXPECT_LT(err, 0.2 * var);  // it learned the target
}

TEST(TreeFit, SameDataSameTrees) {
  std::vector<float> x;
  std::vector<double> y;
  make_data(800, 4, 3, &x, &y);
  TreeFitParams p;
  p.rounds = 20;
  auto a = fit_trees(x, 4, y, p), b = fit_trees(x, 4, y, p);
  ASSERT_TRUE(a && b);
  ASSERT_EQ(a->nodes.size(), b->nodes.size());
  EXPECT_EQ(a->tree_start, b->tree_start);
  for (std::size_t i = 0; i < a->nodes.size(); ++i) {
    EXPECT_EQ(a->nodes[i].feature, b->nodes[i].feature);
    EXPECT_EQ(a->nodes[i].value, b->nodes[i].value);
    EXPECT_EQ(a->nodes[i].left, b->nodes[i].left);
  }
  p.seed = 2;  // another subsample: other trees
  auto c = fit_trees(x, 4, y, p);
  ASSERT_TRUE(c);
  bool differs = c->nodes.size() != a->nodes.size();
  for (std::size_t i = 0; !differs && i < a->nodes.size(); ++i)
    differs = a->nodes[i].value != c->nodes[i].value;
  EXPECT_TRUE(differs);
}

TEST(TreeFit, BadShapesAreErrors) {
  std::vector<float> x(10, 0.0f);
  std::vector<double> y(3, 0.5);
  auto r = fit_trees(x, 4, y, TreeFitParams{});
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("expected 3 rows of 4 features, got 10 values"),
            std::string::npos)
      << r.error().message;
  EXPECT_FALSE(fit_trees({}, 4, {}, TreeFitParams{}));
}

}  // namespace
}  // namespace anomnovic::training
