// tree_fit.hpp: gradient-boosted trees (XGBoost, Debian's libxgboost-dev) for the localizer's
// learned pool score (LocalizeConfig::pool_model, fitted by `anomnovic-train localize`).
//
//   TreeFitParams p;                              // binary:logistic, soft labels in [0, 1]
//   auto m = fit_trees(x, k, y, p);               // x: n rows of k features
//   if (!m) report(m.error().message);
//   float s = component::localize_detail::pool_model_score(*m, row);
//
// The booster is trained single-threaded with a fixed seed (the same data gives the same trees,
// bit for bit) and converted from XGBoost's JSON model to the Localizer's flat node arrays;
// pool_model_score() of the result reproduces XGBoost's own prediction (tests/unit/
// test_tree_fit.cpp).
#pragma once

#include <vector>

#include "anomnovic/component/localize.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::training {

enum class TreeObjective {
  kLogistic,      // binary:logistic on labels in [0, 1]; the model's score is its sigmoid
  kSquaredError,  // reg:squarederror; the prediction is component::localize_detail::tree_margin()
};

struct TreeFitParams {
  TreeObjective objective = TreeObjective::kLogistic;
  int rounds = 1000;  // trees
  int max_depth = 6;
  double eta = 0.03;
  double subsample = 0.8;
  double colsample_bytree = 0.8;
  double min_child_weight = 2.0;
  double lambda = 1.0;  // L2 on the leaf values
  int seed = 1;
};

runtime::Expected<component::PoolModel> fit_trees(const std::vector<float>& x, int k,
                                                  const std::vector<double>& y,
                                                  const TreeFitParams& params);

// XGBoost's own prediction (probabilities, or the regression's values) of a model fitted with the
// same data and parameters, for the tests: fits again and predicts rows x (n x k).
runtime::Expected<std::vector<float>> fit_and_predict_with_xgboost(const std::vector<float>& train,
                                                                   int k,
                                                                   const std::vector<double>& y,
                                                                   const TreeFitParams& params,
                                                                   const std::vector<float>& x);

}  // namespace anomnovic::training
