// tree_fit.cpp: see tree_fit.hpp.
#include "anomnovic/training/tree_fit.hpp"

#include <xgboost/c_api.h>

#include <cmath>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

namespace anomnovic::training {

namespace {

using runtime::make_error;
using runtime::Status;

runtime::Error xgb_error(const char* what) {
  return make_error(Status::kInternal, std::string("XGBoost: ") + what + ": " + XGBGetLastError());
}

struct Booster {
  DMatrixHandle data = nullptr;
  BoosterHandle booster = nullptr;
  ~Booster() {
    if (booster) XGBoosterFree(booster);
    if (data) XGDMatrixFree(data);
  }
};

// Trains params.rounds trees on x (n x k) with labels y into b.
runtime::Result train(const std::vector<float>& x, int k, const std::vector<double>& y,
                      const TreeFitParams& p, Booster* b) {
  const bst_ulong n = y.size();
  if (n == 0 || k <= 0 || x.size() != n * static_cast<bst_ulong>(k)) {
    return make_error(Status::kInvalidArgument,
                      "fit_trees: expected " + std::to_string(n) + " rows of " + std::to_string(k) +
                          " features, got " + std::to_string(x.size()) + " values");
  }
  if (XGDMatrixCreateFromMat(x.data(), n, static_cast<bst_ulong>(k), std::nanf(""), &b->data))
    return xgb_error("DMatrix");
  std::vector<float> label(y.begin(), y.end());
  if (XGDMatrixSetFloatInfo(b->data, "label", label.data(), n)) return xgb_error("labels");
  if (XGBoosterCreate(&b->data, 1, &b->booster)) return xgb_error("booster");
  const std::pair<const char*, std::string> settings[] = {
      {"objective",
       p.objective == TreeObjective::kLogistic ? "binary:logistic" : "reg:squarederror"},
      {"tree_method", "hist"},
      {"nthread", "1"},
      {"seed", std::to_string(p.seed)},
      {"max_depth", std::to_string(p.max_depth)},
      {"eta", std::to_string(p.eta)},
      {"subsample", std::to_string(p.subsample)},
      {"colsample_bytree", std::to_string(p.colsample_bytree)},
      {"min_child_weight", std::to_string(p.min_child_weight)},
      {"lambda", std::to_string(p.lambda)},
      {"base_score", p.objective == TreeObjective::kLogistic ? "0.5" : "0"},
      {"verbosity", "0"},
  };
  for (const auto& [key, value] : settings) {
    if (XGBoosterSetParam(b->booster, key, value.c_str())) return xgb_error(key);
  }
  for (int r = 0; r < p.rounds; ++r) {
    if (XGBoosterUpdateOneIter(b->booster, r, b->data)) return xgb_error("boosting round");
  }
  return {};
}

}  // namespace

runtime::Expected<component::PoolModel> fit_trees(const std::vector<float>& x, int k,
                                                  const std::vector<double>& y,
                                                  const TreeFitParams& params) {
  Booster b;
  if (auto r = train(x, k, y, params, &b); !r) return r.error();
  bst_ulong len = 0;
  const char* buf = nullptr;
  if (XGBoosterSaveModelToBuffer(b.booster, "{\"format\": \"json\"}", &len, &buf))
    return xgb_error("save model");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(buf, buf + len);
  } catch (const std::exception& e) {
    return make_error(Status::kInternal, std::string("XGBoost: its JSON model: ") + e.what());
  }
  // learner.learner_model_param.base_score is a probability for binary:logistic (the margin
  // starts at its logit) and the starting value itself for reg:squarederror. Each tree:
  // left_children / right_children (-1 at a leaf), split_indices, split_conditions (the threshold,
  // or the leaf value at a leaf).
  try {
    const auto& learner = j.at("learner");
    const double base =
        std::stod(learner.at("learner_model_param").at("base_score").get<std::string>());
    component::PoolModel m;
    m.features = k;
    m.base_margin = static_cast<float>(
        params.objective == TreeObjective::kLogistic ? std::log(base / (1.0 - base)) : base);
    for (const auto& tree : learner.at("gradient_booster").at("model").at("trees")) {
      const auto& left = tree.at("left_children");
      const auto& right = tree.at("right_children");
      const auto& split = tree.at("split_indices");
      const auto& cond = tree.at("split_conditions");
      m.tree_start.push_back(static_cast<std::int32_t>(m.nodes.size()));
      for (std::size_t i = 0; i < left.size(); ++i) {
        component::PoolTreeNode node;
        const int l = left[i].get<int>();
        node.value = cond[i].get<float>();
        if (l >= 0) {
          if (right[i].get<int>() != l + 1) {
            return make_error(Status::kInternal,
                              "XGBoost: a right child that does not follow its left sibling");
          }
          node.feature = split[i].get<std::int32_t>();
          node.left = l;
        }
        m.nodes.push_back(node);
      }
    }
    return m;
  } catch (const std::exception& e) {
    return make_error(Status::kInternal, std::string("XGBoost: its JSON model: ") + e.what());
  }
}

runtime::Expected<std::vector<float>> fit_and_predict_with_xgboost(
    const std::vector<float>& train_x, int k, const std::vector<double>& y,
    const TreeFitParams& params, const std::vector<float>& x) {
  Booster b;
  if (auto r = train(train_x, k, y, params, &b); !r) return r.error();
  DMatrixHandle d = nullptr;
  const bst_ulong n = x.size() / static_cast<bst_ulong>(k);
  if (XGDMatrixCreateFromMat(x.data(), n, static_cast<bst_ulong>(k), std::nanf(""), &d))
    return xgb_error("DMatrix");
  std::unique_ptr<void, int (*)(DMatrixHandle)> guard(d, XGDMatrixFree);
  bst_ulong len = 0;
  const float* out = nullptr;
  if (XGBoosterPredict(b.booster, d, 0, 0, 0, &len, &out)) return xgb_error("predict");
  return std::vector<float>(out, out + len);
}

}  // namespace anomnovic::training
