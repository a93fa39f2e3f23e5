// localize_config: JSON round trip, partial files over a base, and errors that name the key.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "anomnovic/component/localize_config.hpp"

namespace anomnovic::component {
namespace {

TEST(LocalizeConfigJson, RoundTripKeepsEveryField) {
  LocalizeConfig c;
  c.table_filter_radius = 3;
  c.table_filter_border = FilterBorder::kZero;
  c.table_threshold = 0.3f;
  c.anomaly_threshold = 0.7f;
  c.recon_scale = 4.87f;
  c.recon_channel_weight[1] = 0.224f;
  c.recon_threshold = 0.9f;
  c.connectivity = 4;
  c.min_area = 8;
  c.max_components = 64;
  c.merge_iou = 0.6f;
  c.multi_intersect_frac = 0.7f;
  c.multi_intersect_count = 3;
  c.score_floor = 0.1f;
  c.use_mask_iou = true;
  c.min_score = 0.05f;
  c.score_mix = 0.25f;
  c.split_depth = 5;
  c.split_rise = 2;
  c.mae_shifts = 4;
  c.mae_zoom = 1.41f;
  const std::string text = localize_config_to_json(c);
  EXPECT_NE(text.find("\"table_threshold\": 0.3,"), std::string::npos) << text;  // shortest form
  auto back = parse_localize_config(text, "x.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_EQ(localize_config_to_json(*back), text);
  EXPECT_EQ(back->table_filter_border, FilterBorder::kZero);
  EXPECT_TRUE(back->use_mask_iou);
  EXPECT_FLOAT_EQ(back->recon_channel_weight[1], 0.224f);
  EXPECT_FLOAT_EQ(back->score_mix, 0.25f);
  EXPECT_EQ(back->split_depth, 5);
  EXPECT_EQ(back->split_rise, 2);
  EXPECT_EQ(back->mae_shifts, 4);
  EXPECT_FLOAT_EQ(back->mae_zoom, 1.41f);
  EXPECT_FALSE(back->rescore);
  EXPECT_NE(text.find("\"rescore\": false"), std::string::npos) << text;
}

TEST(LocalizeConfigJson, RescoreWeightsByFeatureName) {
  LocalizeConfig c;
  c.rescore = true;
  c.rescore_bias = -2.5f;
  for (int k = 0; k < kRescoreFeatures; ++k) c.rescore_weight[k] = 0.125f * (k + 1);
  const std::string text = localize_config_to_json(c);
  EXPECT_NE(text.find("\"bias\": -2.5"), std::string::npos) << text;
  EXPECT_NE(text.find("\"center_x\": 1.625"), std::string::npos) << text;  // 13 * 0.125
  EXPECT_NE(text.find("\"fill\": 2"), std::string::npos) << text;          // 16 * 0.125
  auto back = parse_localize_config(text, "r.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_TRUE(back->rescore);
  EXPECT_FLOAT_EQ(back->rescore_bias, -2.5f);
  for (int k = 0; k < kRescoreFeatures; ++k)
    EXPECT_FLOAT_EQ(back->rescore_weight[k], 0.125f * (k + 1));
  EXPECT_EQ(localize_config_to_json(*back), text);
  // Absent features weigh 0; false turns a base's rescore off.
  auto some =
      parse_localize_config(R"({"rescore": {"bias": 1, "weights": {"log_area": 2}}})", "s.json", c);
  ASSERT_TRUE(some) << some.error().message;
  EXPECT_FLOAT_EQ(some->rescore_weight[2], 2.0f);
  EXPECT_FLOAT_EQ(some->rescore_weight[0], 0.0f);
  EXPECT_FLOAT_EQ(some->rescore_bias, 1.0f);
  auto off = parse_localize_config(R"({"rescore": false})", "o.json", c);
  ASSERT_TRUE(off) << off.error().message;
  EXPECT_FALSE(off->rescore);
}

TEST(LocalizeConfigJson, PartialFileOverridesOnlyItsKeys) {
  LocalizeConfig base;
  base.min_area = 12;
  auto c = parse_localize_config(R"({"anomaly_threshold": 0.35, "_tuned_on": {"AP": 0.5}})",
                                 "p.json", base);
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_FLOAT_EQ(c->anomaly_threshold, 0.35f);
  EXPECT_EQ(c->min_area, 12);
  EXPECT_FLOAT_EQ(c->table_threshold, LocalizeConfig{}.table_threshold);
}

TEST(LocalizeConfigJson, ErrorsNameFileKeyAndValue) {
  auto expect_error = [](const std::string& text, const std::string& needle) {
    auto r = parse_localize_config(text, "cfg.json");
    ASSERT_FALSE(r) << text;
    EXPECT_NE(r.error().message.find("cfg.json"), std::string::npos) << r.error().message;
    EXPECT_NE(r.error().message.find(needle), std::string::npos) << r.error().message;
  };
  expect_error("{", "not valid JSON");
  expect_error("[1]", "expected a JSON object");
  expect_error(R"({"anomaly_treshold": 0.5})", "unknown key \"anomaly_treshold\"");
  expect_error(R"({"min_area": "big"})", "\"min_area\": expected an integer, got \"big\"");
  expect_error(R"({"table_filter_border": "mirror"})", "\"valid_mean\" or \"zero\"");
  expect_error(R"({"recon_channel_weight": [1, 2]})", "an array of 3 numbers");
  expect_error(R"({"use_mask_iou": 1})", "true or false");
  expect_error(R"({"connectivity": 6})", "connectivity");  // the Localizer's range check
  expect_error(R"({"anomaly_threshold": 1.5})", "anomaly_threshold");
  expect_error(R"({"score_mix": 1.5})", "score_mix: expected a value in [0, 1], got 1.5");
  expect_error(R"({"split_depth": 1.5})", "\"split_depth\": expected an integer, got 1.5");
  expect_error(R"({"split_depth": 65})", "split_depth: expected a value in [0, 64], got 65");
  expect_error(R"({"split_rise": -1})", "split_rise: expected a value in [0, 64], got -1");
  expect_error(R"({"mae_shifts": 2.5})", "\"mae_shifts\": expected an integer, got 2.5");
  expect_error(R"({"mae_shifts": 0})", "mae_shifts: expected a value in [1, 16], got 0");
  expect_error(R"({"mae_zoom": "big"})", "\"mae_zoom\": expected a number, got \"big\"");
  expect_error(R"({"mae_zoom": 0.5})", "mae_zoom: expected a value in [1, 4]");
  expect_error(R"({"rescore": 1})", "\"rescore\": expected false or {");
  expect_error(R"({"rescore": {"bias": "x"}})", "\"bias\" is not a number");
  expect_error(R"({"rescore": {"weights": [1]}})", "\"weights\" is not an object");
  expect_error(R"({"rescore": {"weights": {"area": 1}}})",
               "\"rescore\": unknown feature \"area\" (expected one of score, score_sq");
  expect_error(R"({"rescore": {"weights": {"rank": "high"}}})",
               "\"rescore\": weight \"rank\": expected a number, got \"high\"");
  expect_error(R"({"rescore": {"scale": 1}})", "unknown key \"scale\" (expected bias, weights)");
  // Non-finite weights cannot come from JSON; the Localizer's check names them for C++ callers.
  LocalizeConfig inf;
  inf.rescore = true;
  inf.rescore_weight[6] = INFINITY;
  auto l = Localizer::configure(inf, 16, 1);
  ASSERT_FALSE(l);
  EXPECT_NE(l.error().message.find("rescore_weight.rank"), std::string::npos) << l.error().message;
}

TEST(LocalizeConfigJson, VariantsAreWrittenAsDifferencesAndInheritTheRest) {
  LocalizeConfig c;
  c.anomaly_threshold = 0.7f;
  c.min_area = 32;
  c.variant_iou = 0.5f;
  c.variant_support = 2.0f;
  c.variant_support_iou = 0.6f;
  c.variant_soft = 1.5f;
  LocalizeConfig v = c;
  v.anomaly_threshold = 0.9f;
  v.rescore = true;
  v.rescore_bias = -1.5f;
  v.rescore_weight[15] = 3.0f;  // fill
  c.variants.push_back(v);
  v.rescore_weight[15] = 1.0f;
  v.anomaly_threshold = 0.7f;
  v.split_depth = 4;
  c.variants.push_back(v);
  const std::string text = localize_config_to_json(c);
  // Each variant lists only what differs from its parent.
  EXPECT_NE(text.find("\"anomaly_threshold\": 0.9,\n      \"rescore\""), std::string::npos) << text;
  EXPECT_NE(text.find("\"split_depth\": 4"), std::string::npos) << text;
  EXPECT_EQ(text.find("\"min_area\": 32", text.find("\"variants\"")), std::string::npos) << text;
  auto back = parse_localize_config(text, "v.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_EQ(localize_config_to_json(*back), text);
  ASSERT_EQ(back->variants.size(), 2u);
  EXPECT_FLOAT_EQ(back->variant_iou, 0.5f);
  EXPECT_FLOAT_EQ(back->variant_support, 2.0f);
  EXPECT_FLOAT_EQ(back->variant_support_iou, 0.6f);
  EXPECT_FLOAT_EQ(back->variant_soft, 1.5f);
  EXPECT_EQ(text.find("\"variant_soft\"", text.find("\"variants\"")), std::string::npos) << text;
  EXPECT_FLOAT_EQ(back->variants[0].anomaly_threshold, 0.9f);
  EXPECT_EQ(back->variants[0].min_area, 32);  // inherited
  EXPECT_FLOAT_EQ(back->variants[0].rescore_weight[15], 3.0f);
  EXPECT_EQ(back->variants[1].split_depth, 4);
  EXPECT_FLOAT_EQ(back->variants[1].anomaly_threshold, 0.7f);
  // Inheritance does not depend on the key order: "variants" before the parent's fields.
  auto early =
      parse_localize_config(R"({"variants": [{"split_depth": 2}], "min_area": 9})", "e.json");
  ASSERT_TRUE(early) << early.error().message;
  ASSERT_EQ(early->variants.size(), 1u);
  EXPECT_EQ(early->variants[0].min_area, 9);
  EXPECT_EQ(early->variants[0].split_depth, 2);
  EXPECT_EQ(early->split_depth, 0);
  // An empty list turns a base's variants off.
  auto off = parse_localize_config(R"({"variants": []})", "o.json", c);
  ASSERT_TRUE(off);
  EXPECT_TRUE(off->variants.empty());
}

TEST(LocalizeConfigJson, VariantErrorsNameTheVariant) {
  auto expect_error = [](const std::string& text, const std::string& needle) {
    auto r = parse_localize_config(text, "cfg.json");
    ASSERT_FALSE(r) << text;
    EXPECT_NE(r.error().message.find(needle), std::string::npos) << r.error().message;
  };
  expect_error(R"({"variants": 3})", "\"variants\": expected an array of configuration objects");
  expect_error(R"({"variants": [{}, 5]})",
               "cfg.json: \"variants\"[1]: expected a configuration object, got 5");
  expect_error(R"({"variants": [{"min_area": "x"}]})",
               "cfg.json: \"variants\"[0]: \"min_area\": expected an integer, got \"x\"");
  expect_error(R"({"variants": [{"anomaly_treshold": 1}]})",
               "\"variants\"[0]: unknown key \"anomaly_treshold\"");
  expect_error(R"({"variants": [{"variants": []}]})",
               "\"variants\"[0]: a variant has no \"variants\" of its own");
  expect_error(R"({"variants": [{"mae_zoom": 2}]})",
               "variants[0]: mae_shifts / mae_zoom: expected the configuration's 1 / 1, got 1 / 2");
  expect_error(
      R"({"variants": [{"anomaly_threshold": 2}]})",
      "\"variants\"[0]: LocalizeConfig.anomaly_threshold: expected a value in [0, 1], got 2");
  expect_error(R"({"variant_iou": 1.5})", "variant_iou: expected a value in [0, 1], got 1.5");
  expect_error(R"({"variant_support": -1})", "variant_support: expected a value in [0, 100]");
  expect_error(R"({"variant_soft": 20})", "variant_soft: expected a value in [0, 16], got 20");
  expect_error(R"({"variant_soft": "soft"})", "variant_soft");
  expect_error(R"({"variant_support_iou": 2})",
               "variant_support_iou: expected a value in [0, 1], got 2");
  std::string many = R"({"variants": [)";
  for (int i = 0; i < 33; ++i) many += i ? ", {}" : "{}";
  expect_error(many + "]}", "variants (count): expected a value in [0, 32], got 33");
}

// A configuration with one variant and a two-tree pool model (2 members).
LocalizeConfig pooled_config() {
  LocalizeConfig c;
  c.rescore = true;
  c.rescore_bias = 0.25f;
  LocalizeConfig v = c;
  v.anomaly_threshold = 0.8f;
  c.variants.push_back(v);
  c.variant_soft = 2.0f;
  c.pool_model.features = pool_feature_count(2);
  c.pool_model.base_margin = -0.3f;
  c.pool_model.tree_start = {0, 3};
  PoolTreeNode split, left, right, leaf;
  split.feature = kPoolBaseFeatures + 1, split.value = 0.1f, split.left = 1;
  left.value = 0.7f, right.value = -1e-7f, leaf.value = 0.3333333f;
  c.pool_model.nodes = {split, left, right, leaf};
  return c;
}

TEST(LocalizeConfigJson, PoolModelRoundTripsATreePerLine) {
  const LocalizeConfig c = pooled_config();
  const std::string text = localize_config_to_json(c);
  EXPECT_NE(text.find("\n      {\"feature\": [" + std::to_string(kPoolBaseFeatures + 1) +
                      ",-1,-1], \"value\": [0.1,0.7,-1e-07], \"left\": [1,-1,-1]},\n"),
            std::string::npos)
      << text;
  EXPECT_NE(text.find("{\"feature\": [-1], \"value\": [0.3333333], \"left\": [-1]}\n"),
            std::string::npos)
      << text;
  auto back = parse_localize_config(text, "p.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_EQ(localize_config_to_json(*back), text);
  EXPECT_EQ(back->pool_model.features, c.pool_model.features);
  EXPECT_EQ(back->pool_model.base_margin, c.pool_model.base_margin);
  EXPECT_EQ(back->pool_model.tree_start, c.pool_model.tree_start);
  ASSERT_EQ(back->pool_model.nodes.size(), 4u);
  for (std::size_t i = 0; i < 4; ++i) {
    EXPECT_EQ(back->pool_model.nodes[i].feature, c.pool_model.nodes[i].feature);
    EXPECT_EQ(back->pool_model.nodes[i].value, c.pool_model.nodes[i].value);  // bit for bit
    EXPECT_EQ(back->pool_model.nodes[i].left, c.pool_model.nodes[i].left);
  }
  EXPECT_TRUE(back->variants[0].pool_model.empty());  // not inherited by the variants
  // The extra keys (the tuner's provenance) come last; false turns a base's model off.
  const std::string with = localize_config_to_json(c, R"({"_tuned_on": {"images": 3}})");
  EXPECT_NE(with.find("\"_tuned_on\": {\n    \"images\": 3\n  }\n}"), std::string::npos) << with;
  auto off = parse_localize_config(R"({"pool_model": false})", "o.json", c);
  ASSERT_TRUE(off) << off.error().message;
  EXPECT_TRUE(off->pool_model.empty());
  EXPECT_NE(localize_config_to_json(LocalizeConfig{}).find("\"pool_model\": false"),
            std::string::npos);
}

// `good` with `from` replaced by `to` must fail to parse (as cfg.json) with `needle` in the error.
void expect_edit_error(const std::string& good, const std::string& from, const std::string& to,
                       const std::string& needle) {
  std::string text = good;
  const std::size_t at = text.find(from);
  ASSERT_NE(at, std::string::npos) << from;
  text.replace(at, from.size(), to);
  auto r = parse_localize_config(text, "cfg.json");
  ASSERT_FALSE(r) << text;
  EXPECT_NE(r.error().message.find(needle), std::string::npos) << r.error().message;
}

TEST(LocalizeConfigJson, PoolModelErrorsNameTheTreeAndNode) {
  const std::string good = localize_config_to_json(pooled_config());
  auto expect_error = [&](const std::string& from, const std::string& to,
                          const std::string& needle) { expect_edit_error(good, from, to, needle); };
  expect_error("\"value\": [0.1,0.7,-1e-07]", "\"value\": [0.1,0.7]",
               "cfg.json: \"pool_model\".trees[0].value: expected an array of 3 numbers");
  expect_error("\"left\": [1,-1,-1]", "\"left\": [1,-1,\"x\"]",
               "\"pool_model\".trees[0].left[2]: expected an integer, got \"x\"");
  expect_error(
      "\"left\": [1,-1,-1]", "\"left\": [2,-1,-1]",
      "LocalizeConfig.pool_model.trees[0].node[0].left: expected a child in (0, 2), got 2");
  expect_error("\"base_margin\"", "\"margin\"", "\"pool_model\": unknown key \"margin\"");
  expect_error("\"features\": " + std::to_string(pool_feature_count(2)), "\"features\": 3",
               "pool_model.features: expected " + std::to_string(pool_feature_count(2)));
  expect_error("\"pool_model\": {", "\"pool_model\": 1, \"x_pool\": {",
               "\"pool_model\": expected false or an object, got number");
  expect_error("\"variant_support\": 0", "\"variant_support\": 1", "variant_support must be 0");
}

// pooled_config() with a box refinement: four ensembles of one leaf each but the right edge's.
LocalizeConfig refined_config() {
  LocalizeConfig c = pooled_config();
  c.pool_model.features = pool_model_feature_count(2, true);
  const int nr = refine_feature_count(2);
  c.refine_model.resize(4);
  for (int e = 0; e < 4; ++e) {
    PoolModel& m = c.refine_model[e];
    m.features = nr;
    m.tree_start = {0};
    PoolTreeNode leaf;
    leaf.value = 0.01f * (e + 1);
    m.nodes = {leaf};
  }
  PoolModel& right = c.refine_model[2];
  right.tree_start = {0, 3};
  PoolTreeNode split, left, r;
  split.feature = nr - 1, split.value = 0.25f, split.left = 1;
  left.value = -0.125f, r.value = 0.0625f;
  right.nodes = {split, left, r, right.nodes[0]};
  return c;
}

TEST(LocalizeConfigJson, BoxRefinementRoundTripsFourEnsembles) {
  const LocalizeConfig c = refined_config();
  const std::string text = localize_config_to_json(c);
  EXPECT_NE(text.find("\"refine_model\": [\n    {\n      \"features\": " +
                      std::to_string(refine_feature_count(2)) +
                      ",\n      \"base_margin\": 0,\n      \"trees\": [\n        {\"feature\": "
                      "[-1], \"value\": [0.01], \"left\": [-1]}\n      ]\n    },\n"),
            std::string::npos)
      << text;
  auto back = parse_localize_config(text, "r.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_EQ(localize_config_to_json(*back), text);  // every value bit for bit
  ASSERT_TRUE(back->refine());
  EXPECT_EQ(back->refine_model[2].tree_start, c.refine_model[2].tree_start);
  EXPECT_EQ(back->refine_model[2].nodes[0].feature, refine_feature_count(2) - 1);
  EXPECT_EQ(back->refine_model[2].nodes[1].value, -0.125f);
  EXPECT_FALSE(back->variants[0].refine());  // not inherited by the variants
  // Off: its pool model (for the moved boxes) must go too, or be replaced.
  auto mismatch = parse_localize_config(R"({"refine_model": false})", "o.json", c);
  ASSERT_FALSE(mismatch);
  EXPECT_NE(mismatch.error().message.find("o.json: LocalizeConfig.pool_model.features"),
            std::string::npos)
      << mismatch.error().message;
  auto off = parse_localize_config(R"({"refine_model": false, "pool_model": false})", "o.json", c);
  ASSERT_TRUE(off) << off.error().message;
  EXPECT_FALSE(off->refine());
  EXPECT_NE(localize_config_to_json(pooled_config()).find("\"refine_model\": false"),
            std::string::npos);
}

TEST(LocalizeConfigJson, BoxRefinementErrorsNameTheEnsemble) {
  const std::string good = localize_config_to_json(refined_config());
  auto expect_error = [&](const std::string& from, const std::string& to,
                          const std::string& needle) { expect_edit_error(good, from, to, needle); };
  expect_error("\"refine_model\": [", "\"refine_model\": 3, \"x_refine\": [",
               "cfg.json: \"refine_model\": expected false or an array of 4 tree ensembles");
  expect_error("\"value\": [0.25,-0.125,0.0625]", "\"value\": [0.25]",
               "\"refine_model[2]\".trees[0].value: expected an array of 3 numbers");
  expect_error("\"value\": [0.04]", "\"value\": [\"x\"]",
               "\"refine_model[3]\".trees[0].value[0]: expected a number, got \"x\"");
  expect_error("\"features\": " + std::to_string(refine_feature_count(2)),
               "\"features\": " + std::to_string(pool_feature_count(2)),
               "LocalizeConfig.refine_model[0].features: expected " +
                   std::to_string(refine_feature_count(2)));
}

// pooled_config() with a learned ranking: one split on cluster_05, then a leaf.
LocalizeConfig ranked_config() {
  LocalizeConfig c = pooled_config();
  c.rank_model.features = kRankFeatures;
  c.rank_model.base_margin = 0.125f;
  c.rank_model.tree_start = {0, 3};
  PoolTreeNode split, left, right, leaf;
  split.feature = kRankFeatures - 2, split.value = 0.15f, split.left = 1;
  left.value = 0.5f, right.value = -0.75f, leaf.value = 1e-3f;
  c.rank_model.nodes = {split, left, right, leaf};
  return c;
}

TEST(LocalizeConfigJson, RankModelRoundTrips) {
  const LocalizeConfig c = ranked_config();
  const std::string text = localize_config_to_json(c);
  EXPECT_NE(text.find("\"rank_model\": {\n    \"features\": " + std::to_string(kRankFeatures) +
                      ",\n    \"base_margin\": 0.125,\n    \"trees\": [\n      {\"feature\": [" +
                      std::to_string(kRankFeatures - 2) +
                      ",-1,-1], \"value\": [0.15,0.5,-0.75], \"left\": [1,-1,-1]},\n"),
            std::string::npos)
      << text;
  auto back = parse_localize_config(text, "k.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_EQ(localize_config_to_json(*back), text);  // every value bit for bit
  EXPECT_EQ(back->rank_model.tree_start, c.rank_model.tree_start);
  EXPECT_EQ(back->rank_model.nodes[3].value, 1e-3f);
  EXPECT_TRUE(back->variants[0].rank_model.empty());  // not inherited by the variants
  ASSERT_TRUE(Localizer::configure(*back, 32, 8));
  // Off, and the default.
  auto off = parse_localize_config(R"({"rank_model": false})", "o.json", c);
  ASSERT_TRUE(off) << off.error().message;
  EXPECT_TRUE(off->rank_model.empty());
  EXPECT_NE(localize_config_to_json(pooled_config()).find("\"rank_model\": false"),
            std::string::npos);
  // Without its pool model: configure names both.
  auto alone = parse_localize_config(R"({"pool_model": false})", "o.json", c);
  ASSERT_FALSE(alone);
  EXPECT_NE(alone.error().message.find("o.json: LocalizeConfig.rank_model: needs the pool model"),
            std::string::npos)
      << alone.error().message;
}

TEST(LocalizeConfigJson, RankModelErrorsNameTheField) {
  const std::string good = localize_config_to_json(ranked_config());
  auto expect_error = [&](const std::string& from, const std::string& to,
                          const std::string& needle) { expect_edit_error(good, from, to, needle); };
  expect_error("\"rank_model\": {", "\"rank_model\": [], \"x_rank\": {",
               "cfg.json: \"rank_model\": expected false or an object, got array");
  expect_error("\"value\": [0.15,0.5,-0.75]", "\"value\": [0.15,0.5]",
               "\"rank_model\".trees[0].value: expected an array of 3 numbers");
  expect_error("\"features\": " + std::to_string(kRankFeatures), "\"features\": 7",
               "LocalizeConfig.rank_model.features: expected " + std::to_string(kRankFeatures) +
                   " ranking features, got 7");
}

TEST(LocalizeConfigJson, ModelDirectoryFileIsOptionalButChecked) {
  namespace fs = std::filesystem;
  const fs::path dir = fs::temp_directory_path() / ("anomnovic_lc_" + std::to_string(getpid()));
  fs::create_directories(dir);
  auto none = model_localize_config(dir.string());
  ASSERT_TRUE(none);
  EXPECT_EQ(localize_config_to_json(*none), localize_config_to_json(LocalizeConfig{}));
  std::ofstream(dir / "localize.json") << R"({"min_area": 5})";
  auto some = model_localize_config(dir.string());
  ASSERT_TRUE(some) << some.error().message;
  EXPECT_EQ(some->min_area, 5);
  std::ofstream(dir / "localize.json") << R"({"min_area": -5})";
  auto bad = model_localize_config(dir.string());
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("localize.json"), std::string::npos) << bad.error().message;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace anomnovic::component
