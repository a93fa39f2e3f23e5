// test_coco_eval.cpp: COCO bbox evaluation against the pycocotools reference cases of
// docs/models.md §4, edge cases, crowd and tie rules, loaders' errors, noun matching, the CLI.
#include <gtest/gtest.h>
#include <unistd.h>

#include <array>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <vector>

#include "anomnovic/component/coco_eval.hpp"
#include "anomnovic/component/eval_command.hpp"

namespace anomnovic::component {
namespace {

namespace fs = std::filesystem;
using Stats = std::array<double, 12>;

// The reference values are printed with 6 decimals (or are exact): 1e-6 covers the rounding.
constexpr double kRefTol = 1e-6;
// A perfect precision is tp / (tp + fp + eps) = 1 / (1 + 2.2e-16), as in pycocotools.
constexpr double kOneTol = 1e-15;

struct G {
  std::int64_t img, cat;
  std::array<double, 4> box;
  bool crowd = false;
};
struct Dt {
  std::int64_t img, cat;
  std::array<double, 4> box;
  double score;
};

CocoGroundTruth make_gt(const std::vector<std::int64_t>& imgs,
                        const std::vector<std::int64_t>& cats, const std::vector<G>& anns) {
  CocoGroundTruth gt;
  for (auto i : imgs) gt.images.push_back({i, ""});
  for (auto c : cats) gt.categories.push_back({c, "cat" + std::to_string(c)});
  std::int64_t id = 1;
  for (const G& g : anns) {
    CocoAnnotation a;
    a.id = id++;
    a.image_id = g.img;
    a.category_id = g.cat;
    a.bbox = g.box;
    a.area = g.box[2] * g.box[3];
    a.iscrowd = g.crowd;
    gt.annotations.push_back(a);
  }
  return gt;
}

std::vector<CocoDetection> make_dets(const std::vector<Dt>& ds) {
  std::vector<CocoDetection> v;
  for (const Dt& d : ds) {
    CocoDetection c;
    c.image_id = d.img;
    c.category_id = d.cat;
    c.bbox = d.box;
    c.score = d.score;
    v.push_back(c);
  }
  return v;
}

void expect_stats(const Stats& got, const Stats& want, double tol, const std::string& what) {
  for (int i = 0; i < 12; ++i) {
    EXPECT_NEAR(got[i], want[i], tol) << what << " stat " << i << " (" << kCocoStatNames[i] << ")";
  }
}

class TempDir {
 public:
  TempDir() {
    static int counter = 0;
    path_ = fs::temp_directory_path() /
            ("anomnovic_coco_eval_" + std::to_string(getpid()) + "_" + std::to_string(counter++));
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  std::string file(const std::string& name, const std::string& text) const {
    const std::string p = (path_ / name).string();
    std::ofstream(p, std::ios::binary) << text;
    return p;
  }
  std::string path(const std::string& name) const { return (path_ / name).string(); }
  std::size_t count_entries() const {
    return static_cast<std::size_t>(std::distance(fs::directory_iterator(path_), {}));
  }

 private:
  fs::path path_;
};

struct RefCase {
  const char* name;
  CocoGroundTruth gt;
  std::vector<CocoDetection> dets;
  Stats want;
};

std::vector<RefCase> reference_cases() {
  std::vector<RefCase> v;
  v.push_back({"case1",
               make_gt({1}, {1}, {{1, 1, {10, 10, 20, 20}}}),
               make_dets({{1, 1, {10, 10, 20, 20}, .9}}),
               {1, 1, 1, 1, -1, -1, 1, 1, 1, 1, -1, -1}});
  v.push_back({"case2",
               make_gt({1}, {1}, {{1, 1, {0, 0, 100, 100}}, {1, 1, {200, 200, 100, 100}}}),
               make_dets({{1, 1, {0, 0, 100, 100}, .9},
                          {1, 1, {200, 200, 100, 75}, .8},
                          {1, 1, {500, 500, 50, 50}, .7}}),
               {0.801980, 1, 1, -1, -1, 0.801980, 0.5, 0.8, 0.8, -1, -1, 0.8}});
  v.push_back({"case3",
               make_gt({1}, {1}, {{1, 1, {0, 0, 100, 100}}}),
               make_dets({{1, 1, {300, 300, 100, 100}, .95}, {1, 1, {0, 0, 100, 100}, .5}}),
               {0.5, 0.5, 0.5, -1, -1, 0.5, 0, 1, 1, -1, -1, 1}});
  v.push_back({"case4",
               make_gt({1, 2}, {1, 2},
                       {{1, 1, {0, 0, 20, 20}},
                        {1, 2, {50, 50, 60, 60}},
                        {2, 1, {10, 10, 150, 150}},
                        {2, 2, {300, 300, 40, 40}}}),
               make_dets({{1, 1, {1, 1, 20, 20}, .8},
                          {1, 1, {50, 50, 60, 60}, .7},
                          {1, 2, {52, 50, 60, 60}, .6},
                          {2, 1, {10, 10, 150, 140}, .9},
                          {2, 2, {0, 0, 30, 30}, .3}}),
               {0.627723, 0.752475, 0.752475, 0.700000, 0.454455, 0.900000, 0.625, 0.625, 0.625,
                0.7, 0.45, 0.9}});
  v.push_back({"case5",
               make_gt({1}, {1}, {{1, 1, {0, 0, 100, 100}}, {1, 1, {200, 0, 300, 300}, true}}),
               make_dets({{1, 1, {0, 0, 100, 100}, .9},
                          {1, 1, {210, 10, 50, 50}, .8},
                          {1, 1, {300, 100, 50, 50}, .7}}),
               {1, 1, 1, -1, -1, 1, 1, 1, 1, -1, -1, 1}});
  return v;
}

TEST(CocoEval, ThresholdsAreNumpyLinspace) {
  const auto t = coco_iou_thresholds();
  EXPECT_EQ(t[0], 0.5);
  EXPECT_EQ(t[5], 0.75);  // summarize() selects AP75 with ==; must be exact
  EXPECT_EQ(t[8], 0.8999999999999999);
  EXPECT_NE(t[8], 0.9);
  EXPECT_EQ(t[9], 0.95);
  const auto r = coco_recall_thresholds();
  EXPECT_EQ(r[0], 0.0);
  EXPECT_EQ(r[7], 7 * 0.01);
  EXPECT_EQ(r[100], 1.0);
}

TEST(CocoEval, ReferenceCasesMatchPycocotools) {
  for (const RefCase& c : reference_cases()) {
    const CocoEvalResult r = evaluate_coco(c.gt, c.dets, CocoEvalParams{});
    expect_stats(r.stats, c.want, kRefTol, c.name);
  }
}

TEST(CocoEval, ReferenceCasesRoundTripThroughJsonFiles) {
  TempDir dir;
  for (const RefCase& c : reference_cases()) {
    const std::string gp = dir.file(std::string(c.name) + "_gt.json", coco_gt_to_json(c.gt));
    const std::string dp =
        dir.file(std::string(c.name) + "_dt.json", coco_detections_to_json(c.dets));
    auto gt = load_coco_gt(gp);
    ASSERT_TRUE(gt) << gt.error().message;
    auto dets = load_coco_detections(dp, *gt);
    ASSERT_TRUE(dets) << dets.error().message;
    const CocoEvalResult direct = evaluate_coco(c.gt, c.dets, CocoEvalParams{});
    const CocoEvalResult loaded = evaluate_coco(*gt, *dets, CocoEvalParams{});
    expect_stats(loaded.stats, c.want, kRefTol, c.name);
    for (int i = 0; i < 12; ++i)
      EXPECT_EQ(loaded.stats[i], direct.stats[i]) << c.name;  // same doubles
  }
}

TEST(CocoEval, SummaryFormatIsPycocotools) {
  const RefCase c = reference_cases()[1];
  const std::string s = format_coco_summary(evaluate_coco(c.gt, c.dets, CocoEvalParams{}));
  std::istringstream in(s);
  std::vector<std::string> lines;
  for (std::string l; std::getline(in, l);) lines.push_back(l);
  ASSERT_EQ(lines.size(), 12u);
  EXPECT_EQ(lines[0],
            " Average Precision  (AP) @[ IoU=0.50:0.95 | area=   all | maxDets=100 ] = 0.802");
  EXPECT_EQ(lines[2],
            " Average Precision  (AP) @[ IoU=0.75      | area=   all | maxDets=100 ] = 1.000");
  EXPECT_EQ(lines[3],
            " Average Precision  (AP) @[ IoU=0.50:0.95 | area= small | maxDets=100 ] = -1.000");
  EXPECT_EQ(lines[6],
            " Average Recall     (AR) @[ IoU=0.50:0.95 | area=   all | maxDets=  1 ] = 0.500");
  EXPECT_EQ(lines[10],
            " Average Recall     (AR) @[ IoU=0.50:0.95 | area=medium | maxDets=100 ] = -1.000");
}

TEST(CocoEval, IouTieAtThresholdMatches) {
  // [200,200,100,75] vs [200,200,100,100]: IoU exactly 0.75 (7500 / 10000).
  EXPECT_EQ(coco_box_iou({200, 200, 100, 75}, {200, 200, 100, 100}, false), 0.75);
  const RefCase c = reference_cases()[1];
  const CocoEvalResult r = evaluate_coco(c.gt, c.dets, CocoEvalParams{});
  ASSERT_EQ(r.iou_thrs[5], 0.75);
  EXPECT_EQ(r.recall_at(5, 0, 0, 2), 1.0);  // matched at t = 0.75 (IoU == t)
  EXPECT_EQ(r.recall_at(6, 0, 0, 2), 0.5);  // not at t = 0.8
}

TEST(CocoEval, LaterGtWithEqualIouReplacesTheBest) {
  // det1 lies midway between GT a and GT b (IoU 80/120 with both, the same double). The scan
  // keeps the later GT on equal IoU (the skip test is IoU < best), so det1 takes b and det2
  // (IoU 1 with a, 60/140 with b) takes a: two TPs. Keeping the first would leave det2 an FP.
  const auto gt = make_gt({1}, {1}, {{1, 1, {0, 0, 10, 10}}, {1, 1, {4, 0, 10, 10}}});
  const auto dets = make_dets({{1, 1, {2, 0, 10, 10}, .9}, {1, 1, {0, 0, 10, 10}, .8}});
  ASSERT_EQ(coco_box_iou(dets[0].bbox, gt.annotations[0].bbox, false),
            coco_box_iou(dets[0].bbox, gt.annotations[1].bbox, false));
  const CocoEvalResult r = evaluate_coco(gt, dets, CocoEvalParams{});
  EXPECT_NEAR(r.stats[1], 1.0, kOneTol);    // AP50
  EXPECT_EQ(r.recall_at(0, 0, 0, 2), 1.0);  // both GTs matched at IoU 0.5
}

TEST(CocoEval, CrowdIouIsOverDetectionArea) {
  const std::array<double, 4> crowd{200, 0, 300, 300}, d{210, 10, 50, 50};
  EXPECT_EQ(coco_box_iou(d, crowd, true), 1.0);
  EXPECT_DOUBLE_EQ(coco_box_iou(d, crowd, false), 2500.0 / 90000.0);
  EXPECT_EQ(coco_box_iou({0, 0, 10, 10}, {10, 0, 10, 10}, false), 0.0);  // touching: w <= 0
}

TEST(CocoEval, CrowdMatchesManyAndIsIgnored) {
  // Case5: a crowd GT absorbs any number of detections inside it, which are then ignored.
  RefCase c = reference_cases()[4];
  const CocoEvalResult with_crowd = evaluate_coco(c.gt, c.dets, CocoEvalParams{});
  EXPECT_NEAR(with_crowd.stats[0], 1.0, kOneTol);
  c.gt.annotations.pop_back();
  const CocoEvalResult without = evaluate_coco(c.gt, c.dets, CocoEvalParams{});
  EXPECT_NEAR(without.stats[0], 1.0, kOneTol);  // FPs ranked after the only TP: AP stays 1
  // With the two dets inside the crowd region ranked first: ignored with the crowd GT (AP 1),
  // false positives without it (precision 1/3 at every recall point).
  c = reference_cases()[4];
  c.dets[1].score = 0.95;
  c.dets[2].score = 0.99;
  EXPECT_NEAR(evaluate_coco(c.gt, c.dets, CocoEvalParams{}).stats[0], 1.0, kOneTol);
  c.gt.annotations.pop_back();
  EXPECT_NEAR(evaluate_coco(c.gt, c.dets, CocoEvalParams{}).stats[0], 1.0 / 3.0, 1e-12);
}

TEST(CocoEval, MatchToGtIdZeroCountsAsUnmatchedAsInPycocotools) {
  // cocoeval.py records a match as the GT's id in dtMatches and tests it for truth: a GT with
  // id 0 is matched (no other det can take it) but its det counts as a false positive.
  auto gt = make_gt({1}, {1}, {{1, 1, {0, 0, 10, 10}}});
  gt.annotations[0].id = 0;
  const auto dets = make_dets({{1, 1, {0, 0, 10, 10}, .9}});
  const CocoEvalResult r = evaluate_coco(gt, dets, CocoEvalParams{});
  EXPECT_EQ(r.stats[0], 0.0);
  EXPECT_EQ(r.stats[8], 0.0);
  gt.annotations[0].id = 1;
  EXPECT_NEAR(evaluate_coco(gt, dets, CocoEvalParams{}).stats[0], 1.0, kOneTol);
}

TEST(CocoEval, OnlyCrowdGtGivesNoEntries) {
  const auto gt = make_gt({1}, {1}, {{1, 1, {0, 0, 100, 100}, true}});
  const auto dets = make_dets({{1, 1, {0, 0, 100, 100}, .9}});
  const CocoEvalResult r = evaluate_coco(gt, dets, CocoEvalParams{});
  for (double s : r.stats) EXPECT_EQ(s, -1.0);  // npig == 0: category skipped
}

TEST(CocoEval, NonCrowdGtIsPreferredOverCrowd) {
  // The det overlaps the regular GT with IoU 0.6 and lies fully inside the crowd region (crowd
  // IoU 1). GTs are scanned non-ignored first and the scan stops at the first ignored GT once a
  // non-ignored one matched, so it matches the regular GT: a TP.
  const auto gt =
      make_gt({1}, {1}, {{1, 1, {0, 0, 100, 100}, true}, {1, 1, {0, 0, 100, 100.0 / 0.6}}});
  const auto dets = make_dets({{1, 1, {0, 0, 100, 100}, .9}});
  ASSERT_NEAR(coco_box_iou(dets[0].bbox, gt.annotations[1].bbox, false), 0.6, 1e-12);
  const CocoEvalResult r = evaluate_coco(gt, dets, CocoEvalParams{});
  EXPECT_NEAR(r.stats[1], 1.0, kOneTol);  // AP50: matched the regular GT
  // AP75: IoU 0.6 is too low for the regular GT; the det matches the crowd region and is
  // ignored: no TP (and no FP), AP 0.
  EXPECT_EQ(r.stats[2], 0.0);
}

TEST(CocoEval, NoDetectionsAtAll) {
  const auto gt = make_gt({1}, {1}, {{1, 1, {10, 10, 20, 20}}});
  const CocoEvalResult r = evaluate_coco(gt, {}, CocoEvalParams{});
  expect_stats(r.stats, {0, 0, 0, 0, -1, -1, 0, 0, 0, 0, -1, -1}, 0.0, "no dets");
}

TEST(CocoEval, CategoryWithoutGtIsSkipped) {
  auto gt = make_gt({1}, {1, 2}, {{1, 1, {10, 10, 20, 20}}});
  const auto dets = make_dets({{1, 1, {10, 10, 20, 20}, .9}, {1, 2, {50, 50, 20, 20}, .95}});
  const CocoEvalResult r = evaluate_coco(gt, dets, CocoEvalParams{});
  const RefCase c1 = reference_cases()[0];
  const CocoEvalResult only1 = evaluate_coco(c1.gt, c1.dets, CocoEvalParams{});
  for (int i = 0; i < 12; ++i) EXPECT_EQ(r.stats[i], only1.stats[i]) << i;  // bit-identical
  ASSERT_EQ(r.per_category_ap.size(), 2u);
  EXPECT_NEAR(r.per_category_ap[0], 1.0, kOneTol);
  EXPECT_EQ(r.per_category_ap[1], -1.0);
}

TEST(CocoEval, DetectionsOfCategoryAbsentFromGtAreIgnored) {
  const RefCase c = reference_cases()[1];
  auto dets = c.dets;
  dets.push_back(make_dets({{1, 99, {0, 0, 100, 100}, .99}})[0]);
  CocoDetection no_cat;  // a noun that matched nothing
  no_cat.image_id = 1;
  no_cat.bbox = {0, 0, 10, 10};
  no_cat.score = 1.0;
  no_cat.noun = "zebra";
  dets.push_back(no_cat);
  expect_stats(evaluate_coco(c.gt, dets, CocoEvalParams{}).stats, c.want, kRefTol, "cat 99");
}

TEST(CocoEval, ImageWithDetectionsButNoGt) {
  // A higher-scored FP on image 2: AP 0.5 as case3, but AR1 = 1 since maxDets is per image.
  auto gt = make_gt({1, 2}, {1}, {{1, 1, {0, 0, 100, 100}}});
  const auto dets = make_dets({{2, 1, {0, 0, 100, 100}, .95}, {1, 1, {0, 0, 100, 100}, .5}});
  expect_stats(evaluate_coco(gt, dets, CocoEvalParams{}).stats,
               {0.5, 0.5, 0.5, -1, -1, 0.5, 1, 1, 1, -1, -1, 1}, 1e-12, "img 2 without GT");
}

TEST(CocoEval, ClassAgnosticDiffersFromPerCategory) {
  // Right box, wrong class: per category a miss (AP 0; cat 2 has no GT), class-agnostic a hit.
  const auto gt = make_gt({1}, {1, 2}, {{1, 1, {0, 0, 100, 100}}});
  const auto dets = make_dets({{1, 2, {0, 0, 100, 100}, .9}});
  const CocoEvalResult per_cat = evaluate_coco(gt, dets, CocoEvalParams{true});
  const CocoEvalResult agnostic = evaluate_coco(gt, dets, CocoEvalParams{false});
  EXPECT_EQ(per_cat.stats[0], 0.0);
  EXPECT_EQ(per_cat.stats[8], 0.0);
  EXPECT_NEAR(agnostic.stats[0], 1.0, kOneTol);
  EXPECT_NEAR(agnostic.stats[8], 1.0, kOneTol);
  ASSERT_EQ(agnostic.cat_ids.size(), 1u);
  EXPECT_EQ(agnostic.cat_ids[0], -1);
  // Case4 pooled: dets of both categories compete for all GTs of the image.
  const RefCase c4 = reference_cases()[3];
  const CocoEvalResult a4 = evaluate_coco(c4.gt, c4.dets, CocoEvalParams{false});
  // Hand count at IoU 0.5: img1 dets .8 (IoU 0.82 with GT1) TP, .7 TP (GT2 exact), .6 FP;
  // img2 .9 TP, .3 FP. 3 of 4 GTs ... all 4 GTs: img2 GT2 [300,300,40,40] unmatched -> rc 3/4.
  EXPECT_EQ(a4.recall_at(0, 0, 0, 2), 0.75);
  EXPECT_NE(a4.stats[0], c4.want[0]);
}

TEST(CocoEval, PairwiseSumMatchesNumpyStructure) {
  std::vector<double> v(1000);
  for (std::size_t i = 0; i < v.size(); ++i) v[i] = 1.0 / static_cast<double>(i + 1);
  long double ref = 0;
  for (double x : v) ref += x;
  // Pairwise summation error is O(log n * eps); 1e-13 is generous for a sum of ~7.5.
  EXPECT_NEAR(numpy_pairwise_sum(v.data(), v.size()), static_cast<double>(ref), 1e-13);
  const double s3 = numpy_pairwise_sum(v.data(), 3);
  EXPECT_EQ(s3, ((0.0 + v[0]) + v[1]) + v[2]);  // n < 8: sequential
}

// ---------------------------------------------------------------------------------------------
// Loaders.

const char* kGoodGt = R"({"images":[{"id":1}],"categories":[{"id":1,"name":"cup"}],
  "annotations":[{"id":1,"image_id":1,"category_id":1,"bbox":[0,0,10,10],"area":100,"iscrowd":0}]})";

std::string gt_error(const std::string& text) {
  TempDir dir;
  const std::string p = dir.file("gt.json", text);
  auto gt = load_coco_gt(p);
  EXPECT_FALSE(gt) << text;
  if (gt) return "";
  EXPECT_EQ(gt.error().message.rfind(p + ": ", 0), 0u)
      << "must name the file: " << gt.error().message;
  return gt.error().message.substr(p.size() + 2);
}

std::string dets_error(const std::string& text) {
  TempDir dir;
  auto gt = parse_coco_gt(kGoodGt, "gt.json");
  EXPECT_TRUE(gt);
  const std::string p = dir.file("dets.json", text);
  auto d = load_coco_detections(p, *gt);
  EXPECT_FALSE(d) << text;
  if (d) return "";
  EXPECT_EQ(d.error().message.rfind(p + ": ", 0), 0u)
      << "must name the file: " << d.error().message;
  return d.error().message.substr(p.size() + 2);
}

TEST(CocoLoad, GoodFilesLoad) {
  auto gt = parse_coco_gt(kGoodGt, "gt.json");
  ASSERT_TRUE(gt) << gt.error().message;
  EXPECT_EQ(gt->annotations.size(), 1u);
  auto d = parse_coco_detections(R"([{"image_id":1,"category_id":1,"bbox":[0,0,10,10],"score":0.5},
    {"image_id":1,"noun":"Cup","bbox":[0,0,10,10],"score":0.4},
    {"image_id":1,"name":"mug","bbox":[0,0,10,10],"score":0.3}])",
                                 "d.json", *gt);
  ASSERT_TRUE(d) << d.error().message;
  ASSERT_EQ(d->size(), 3u);
  EXPECT_FALSE((*d)[1].category_id.has_value());
  EXPECT_EQ((*d)[1].noun, "Cup");
  EXPECT_EQ((*d)[2].noun, "mug");  // "name" is accepted for "noun"
}

TEST(CocoLoad, MissingAreaDefaultsToBoxArea) {
  auto gt = parse_coco_gt(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"cup"}],
    "annotations":[{"id":1,"image_id":1,"category_id":1,"bbox":[0,0,10,20]}]})",
                          "gt.json");
  ASSERT_TRUE(gt) << gt.error().message;
  EXPECT_EQ(gt->annotations[0].area, 200.0);
  EXPECT_FALSE(gt->annotations[0].iscrowd);
}

TEST(CocoLoad, GtErrorsNameFileAndField) {
  EXPECT_NE(gt_error("{not json").find("not valid JSON"), std::string::npos);
  EXPECT_NE(gt_error("[]").find("top level: expected an object"), std::string::npos);
  EXPECT_EQ(gt_error(R"({"images":[],"categories":[]})"), "annotations: missing (required field)");
  EXPECT_EQ(gt_error(R"({"images":[{"id":"1"}],"categories":[],"annotations":[]})"),
            "images[0].id: expected an integer, got string \"1\"");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
    "annotations":[{"id":1,"image_id":1,"category_id":1}]})"),
            "annotations[0].bbox: missing (required field)");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
    "annotations":[{"id":1,"image_id":1,"category_id":1,"bbox":[0,0,1,1]},
                   {"id":2,"image_id":1,"category_id":1,"bbox":[0,0,1,1]},
                   {"id":3,"image_id":1,"category_id":1,"bbox":[0,0,1,1]},
                   {"id":4,"image_id":1,"category_id":1,"bbox":[0,0,1]}]})"),
            "annotations[3].bbox: expected 4 numbers, got 3");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
    "annotations":[{"id":1,"image_id":1,"category_id":1,"bbox":[0,0,-1,1]}]})"),
            "annotations[0].bbox: expected width and height >= 0, got w=-1 h=1");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
    "annotations":[{"id":1,"image_id":1,"category_id":1,"bbox":[0,0,1,1]},
                   {"id":1,"image_id":1,"category_id":1,"bbox":[0,0,2,2]}]})"),
            "annotations[1].id: duplicate annotation id 1");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
    "annotations":[{"id":1,"image_id":5,"category_id":1,"bbox":[0,0,1,1]}]})"),
            "annotations[0].image_id: expected the id of an entry of images, got 5");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
    "annotations":[{"id":1,"image_id":1,"category_id":1,"bbox":[0,0,1,1],"iscrowd":2}]})"),
            "annotations[0].iscrowd: expected 0 or 1, got integer 2");
  EXPECT_EQ(gt_error(R"({"images":[{"id":1}],"categories":[{"id":1}],"annotations":[]})"),
            "categories[0].name: missing (required field)");
  TempDir dir;
  auto missing = load_coco_gt(dir.path("absent.json"));
  ASSERT_FALSE(missing);
  EXPECT_NE(missing.error().message.find("absent.json: cannot open"), std::string::npos);
}

TEST(CocoLoad, DetectionErrorsNameFileAndField) {
  EXPECT_NE(dets_error("[{]").find("not valid JSON"), std::string::npos);
  EXPECT_EQ(dets_error(R"({"image_id":1})"),
            "top level: expected an array of detections, got an object");
  EXPECT_EQ(dets_error(R"([{"image_id":7,"category_id":1,"bbox":[0,0,1,1],"score":1}])"),
            "[0].image_id: expected the id of an image of the ground truth, got 7");
  EXPECT_EQ(dets_error(R"([{"image_id":1,"category_id":1,"bbox":[0,0,1,1]}])"),
            "[0].score: missing (required field)");
  EXPECT_EQ(dets_error(R"([{"image_id":1,"category_id":1,"bbox":[0,0,1,1],"score":"high"}])"),
            "[0].score: expected a number, got string \"high\"");
  EXPECT_EQ(dets_error(R"([{"image_id":1,"category_id":1,"bbox":[0,0,1,-2],"score":1}])"),
            "[0].bbox: expected width and height >= 0, got w=1 h=-2");
  EXPECT_EQ(dets_error(R"([{"image_id":1,"bbox":[0,0,1,1],"score":1}])"),
            "[0]: expected a category_id or a non-empty noun (or name)");
  EXPECT_EQ(dets_error(R"([{"image_id":1,"category_id":1.5,"bbox":[0,0,1,1],"score":1}])"),
            "[0].category_id: expected an integer, got number 1.5");
}

// ---------------------------------------------------------------------------------------------
// Nouns.

TEST(CocoNouns, Normalize) {
  EXPECT_EQ(normalize_noun("  Teddy \t_Bear "), "teddy bear");
  EXPECT_EQ(normalize_noun("dining_table"), "dining table");
  EXPECT_EQ(normalize_noun(""), "");
}

// A hand-written file in WordNet data.noun format (licence header lines start with spaces).
const char* kMiniWordnet =
    "  1 This software and database is being provided to you, the LICENSEE, by\n"
    "  2 Princeton University under the following license.\n"
    "02958343 06 n 05 car 0 auto 0 automobile 0 machine 6 motorcar 0 031 @ 03791235 n 0000 | a "
    "motor vehicle\n"
    "04256520 06 n 03 sofa 0 couch 0 lounge 0 002 @ 04177931 n 0000 | an upholstered seat\n"
    "03147509 06 n 01 cup 0 003 @ 03153375 n 0000 | a small open container\n"
    "0a000001 06 n 0a one 0 two 0 three 0 four 0 five 0 six 0 seven 0 eight 0 nine 0 dining_table "
    "0 "
    "000 | hex word count 0a = 10\n";

TEST(CocoNouns, WordnetFileParses) {
  TempDir dir;
  auto s = SynonymSets::load_wordnet_data(dir.file("data.noun", kMiniWordnet));
  ASSERT_TRUE(s) << s.error().message;
  EXPECT_EQ(s->size(), 4u);
  EXPECT_TRUE(s->are_synonyms("Automobile", "car"));
  EXPECT_TRUE(s->are_synonyms("couch", "Sofa"));
  EXPECT_TRUE(s->are_synonyms("one", "dining table"));  // 10th word of a 0x0a-word synset
  EXPECT_FALSE(s->are_synonyms("car", "sofa"));
  EXPECT_FALSE(s->are_synonyms("car", "unknown"));
  auto bad = SynonymSets::load_wordnet_data(dir.file("bad.noun", "02958343 06 n 05 car 0\n"));
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("bad.noun: line 1: expected 5 words, got 1"),
            std::string::npos)
      << bad.error().message;
}

TEST(CocoNouns, ExactThenSynonymMatching) {
  TempDir dir;
  auto syn = SynonymSets::load_wordnet_data(dir.file("data.noun", kMiniWordnet));
  ASSERT_TRUE(syn);
  CocoGroundTruth gt = make_gt({1}, {3, 1, 2}, {});
  gt.categories[0].name = "Couch";
  gt.categories[1].name = "car";
  gt.categories[2].name = "dining table";
  std::vector<CocoDetection> d(6);
  d[0].noun = " CAR ";
  d[1].noun = "automobile";
  d[2].noun = "sofa";
  d[3].noun = "dining_table";
  d[4].noun = "zebra";
  d[5].noun = "car";
  d[5].category_id = 2;  // a valid category wins over the noun
  auto exact_only = d;
  const NounMatchStats a = resolve_detection_nouns(gt, &*syn, &d);
  EXPECT_EQ(a.exact, 2u);
  EXPECT_EQ(a.synonym, 2u);
  EXPECT_EQ(a.unmatched, 1u);
  EXPECT_EQ(d[0].category_id, 1);
  EXPECT_EQ(d[1].category_id, 1);
  EXPECT_EQ(d[2].category_id, 3);
  EXPECT_EQ(d[3].category_id, 2);
  EXPECT_FALSE(d[4].category_id.has_value());
  EXPECT_EQ(d[5].category_id, 2);
  const NounMatchStats b = resolve_detection_nouns(gt, nullptr, &exact_only);
  EXPECT_EQ(b.exact, 2u);
  EXPECT_EQ(b.synonym, 0u);
  EXPECT_EQ(b.unmatched, 3u);  // automobile, sofa (GT says Couch), zebra
  EXPECT_FALSE(exact_only[1].category_id.has_value());
}

TEST(CocoNouns, RealWordnetIfInstalled) {
  const char* env = std::getenv("ANOMNOVIC_WORDNET_DATA_NOUN");
  const std::string path = env != nullptr ? env : "/usr/share/wordnet/data.noun";
  if (!fs::exists(path)) {
    GTEST_SKIP() << path << " not found (install Debian wordnet-base, or set "
                 << "ANOMNOVIC_WORDNET_DATA_NOUN)";
  }
  auto s = SynonymSets::load_wordnet_data(path);
  ASSERT_TRUE(s) << s.error().message;
  EXPECT_EQ(s->size(), 82115u);  // WordNet 3.0 noun synsets
  EXPECT_TRUE(s->are_synonyms("automobile", "car"));
  EXPECT_TRUE(s->are_synonyms("sofa", "couch"));
  EXPECT_TRUE(s->are_synonyms("mug", "mug"));
  EXPECT_FALSE(s->are_synonyms("cup", "banana"));
  // Direct hypernym / hyponym links (pointer "@" of data.noun), in both directions.
  EXPECT_TRUE(s->are_close("dog", "canine"));
  EXPECT_TRUE(s->are_close("canine", "dog"));
  EXPECT_TRUE(s->are_close("car", "motor vehicle"));
  EXPECT_TRUE(s->are_close("cup", "container"));
  EXPECT_FALSE(s->are_close("dog", "carnivore"));  // two levels up: not direct
  EXPECT_FALSE(s->are_close("cup", "banana"));
}

CocoGroundTruth cci_gt() {
  CocoGroundTruth gt;
  gt.images = {{1, "a.png"}, {2, "b.png"}};
  gt.categories = {{1, "cup"}, {2, "car"}, {3, "dog"}, {4, "apple"}, {5, "pen"}};
  gt.annotations = {{1, 1, 1, {0, 0, 10, 10}, 100, false},
                    {2, 1, 2, {20, 0, 10, 10}, 100, false},
                    {3, 1, 3, {40, 0, 10, 10}, 100, false},
                    {4, 2, 4, {0, 0, 10, 10}, 100, false},
                    {5, 2, 5, {40, 40, 10, 10}, 100, false},
                    {6, 2, 1, {70, 70, 10, 10}, 100, true}};  // crowd: not an object
  return gt;
}

TEST(CocoCci, CorrectCloseIncorrectMissedFromHandBuiltWordnet) {
  SynonymSets wn;
  wn.add_set({"cup"});
  wn.add_set({"car", "automobile"});
  const std::uint32_t dog = wn.add_set({"dog"});
  const std::uint32_t canine = wn.add_set({"canine"});
  wn.add_hypernym(dog, canine);
  wn.add_set({"apple"});
  const CocoGroundTruth gt = cci_gt();
  auto det = [](std::int64_t img, std::array<double, 4> box, double score, const char* noun) {
    CocoDetection d;
    d.image_id = img, d.bbox = box, d.score = score, d.noun = noun;
    return d;
  };
  const std::vector<CocoDetection> dets = {
      det(1, {0, 0, 10, 9}, 0.9, "Cup"),           // correct (normalised)
      det(1, {0, 0, 10, 10}, 0.5, "banana"),       // lower score on the same object: ignored
      det(1, {21, 0, 10, 10}, 0.8, "automobile"),  // correct: synonym
      det(1, {40, 1, 10, 10}, 0.7, "canine"),      // close: direct hypernym
      det(2, {3, 0, 10, 10}, 0.95, "apple"),       // IoU 0.54: counts...
      det(2, {6, 0, 10, 10}, 0.99, "pear"),        // ...this one has IoU 0.25 < 0.5: ignored
  };                                               // object 5 (pen): missed
  const CciResult r = evaluate_cci(gt, dets, &wn);
  EXPECT_EQ(r.objects, 5u);
  EXPECT_EQ(r.correct, 3u);  // cup, car, apple
  EXPECT_EQ(r.close, 1u);
  EXPECT_EQ(r.incorrect, 0u);
  EXPECT_EQ(r.missed, 1u);
  EXPECT_DOUBLE_EQ(r.accuracy, 3.5 / 5);
  EXPECT_DOUBLE_EQ(r.accuracy_detected, 3.5 / 4);
  // Without WordNet only exact names count.
  const CciResult plain = evaluate_cci(gt, dets, nullptr);
  EXPECT_EQ(plain.correct, 2u);
  EXPECT_EQ(plain.incorrect, 2u);
  // A detection without a noun uses its category's name; with neither it is unlabeled.
  std::vector<CocoDetection> cat_only = {det(1, {0, 0, 10, 10}, 0.9, ""),
                                         det(1, {20, 0, 10, 10}, 0.9, "")};
  cat_only[0].category_id = 1;
  const CciResult c = evaluate_cci(gt, cat_only, &wn);
  EXPECT_EQ(c.correct, 1u);
  EXPECT_EQ(c.unlabeled, 1u);
  EXPECT_EQ(c.incorrect, 1u);
  EXPECT_EQ(c.missed, 3u);
}

// ---------------------------------------------------------------------------------------------
// CLI.

std::string read_all(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

struct CliRun {
  int code;
  std::string out, err;
};

CliRun run_cli(const EvalCommandArgs& a) {
  std::FILE* out = std::tmpfile();
  std::FILE* err = std::tmpfile();
  const int code = run_eval_command(a, out, err);
  auto slurp = [](std::FILE* f) {
    std::string s;
    std::rewind(f);
    char buf[4096];
    for (std::size_t n; (n = std::fread(buf, 1, sizeof(buf), f)) > 0;) s.append(buf, n);
    std::fclose(f);
    return s;
  };
  return {code, slurp(out), slurp(err)};
}

TEST(CocoCli, WritesSummaryJsonAndPlot) {
  TempDir dir;
  const RefCase c = reference_cases()[3];
  EvalCommandArgs a;
  a.gt = dir.file("gt.json", coco_gt_to_json(c.gt));
  a.dets = dir.file("dets.json", coco_detections_to_json(c.dets));
  a.json_out = dir.path("out.json");
  a.plots_dir = dir.path("plots");
  const CliRun r = run_cli(a);
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(
      r.out.find(" Average Precision  (AP) @[ IoU=0.50:0.95 | area=   all | maxDets=100 ] = 0.628"),
      std::string::npos)
      << r.out;
  const auto j = nlohmann::json::parse(read_all(a.json_out));
  EXPECT_NEAR(j["stats"]["AP"].get<double>(), c.want[0], kRefTol);
  EXPECT_NEAR(j["stats"]["ARm"].get<double>(), c.want[10], kRefTol);
  ASSERT_EQ(j["per_category"].size(), 2u);
  EXPECT_EQ(j["per_category"][0]["name"], "cat1");
  const std::string png = read_all(dir.path("plots/pr_curves.png"));
  ASSERT_GT(png.size(), 8u);
  EXPECT_EQ(png.substr(1, 3), "PNG");
  // Only the outputs, no temporaries left: gt, dets, out.json, plots/.
  EXPECT_EQ(dir.count_entries(), 4u);
}

TEST(CocoCli, NounDetectionsEvaluateLikeCategoryIds) {
  TempDir dir;
  RefCase c = reference_cases()[3];
  c.gt.categories[0].name = "Coffee Mug";
  c.gt.categories[1].name = "car";
  std::vector<CocoDetection> nouns = c.dets;
  for (CocoDetection& d : nouns) {
    d.noun = *d.category_id == 1 ? "coffee_mug" : "automobile";
    d.category_id.reset();
  }
  EvalCommandArgs a;
  a.gt = dir.file("gt.json", coco_gt_to_json(c.gt));
  a.dets = dir.file("dets.json", coco_detections_to_json(nouns));
  a.wordnet = dir.file("data.noun", kMiniWordnet);
  a.json_out = dir.path("out.json");
  const CliRun r = run_cli(a);
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.err.find("3 exact, 2 synonym, 0 unmatched"), std::string::npos) << r.err;
  const auto j = nlohmann::json::parse(read_all(a.json_out));
  EXPECT_NEAR(j["stats"]["AP"].get<double>(), c.want[0], kRefTol);
}

TEST(CocoCli, CciLineAndJson) {
  TempDir dir;
  EvalCommandArgs a;
  a.gt = dir.file("gt.json", coco_gt_to_json(cci_gt()));
  CocoDetection d;
  d.image_id = 1, d.bbox = {0, 0, 10, 10}, d.score = 0.9, d.noun = "cup";
  a.dets = dir.file("dets.json", coco_detections_to_json({d}));
  a.json_out = dir.path("out.json");
  a.cci = true;
  const CliRun r = run_cli(a);
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.out.find("objects 5: correct 1, close 0, incorrect 0 (unlabeled 0), missed 4; "
                       "accuracy 0.200, on detected objects 1.000"),
            std::string::npos)
      << r.out;
  const auto j = nlohmann::json::parse(read_all(a.json_out));
  EXPECT_EQ(j["cci"]["correct"], 1);
  EXPECT_EQ(j["cci"]["missed"], 4);
}

TEST(CocoCli, BadInputFailsAndWritesNothing) {
  TempDir dir;
  const std::string good_gt = dir.file("gt.json", kGoodGt);
  const std::string good_dets =
      dir.file("dets.json", R"([{"image_id":1,"category_id":1,"bbox":[0,0,10,10],"score":1}])");
  struct Bad {
    std::string gt, dets, expect;
  };
  const std::vector<Bad> bad = {
      {dir.file("nonjson.json", "garbage"), good_dets, "nonjson.json: not valid JSON"},
      {dir.file("nobbox.json", R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
        "annotations":[{"id":1,"image_id":1,"category_id":1}]})"),
       good_dets, "nobbox.json: annotations[0].bbox: missing"},
      {dir.file("type.json", R"({"images":[{"id":1.5}],"categories":[],"annotations":[]})"),
       good_dets, "type.json: images[0].id: expected an integer, got number 1.5"},
      {dir.file("dup.json", R"({"images":[{"id":1}],"categories":[{"id":1,"name":"a"}],
        "annotations":[{"id":4,"image_id":1,"category_id":1,"bbox":[0,0,1,1]},
                       {"id":4,"image_id":1,"category_id":1,"bbox":[0,0,1,1]}]})"),
       good_dets, "dup.json: annotations[1].id: duplicate annotation id 4"},
      {good_gt,
       dir.file("neg.json", R"([{"image_id":1,"category_id":1,"bbox":[0,0,-3,1],"score":1}])"),
       "neg.json: [0].bbox: expected width and height >= 0"},
      {good_gt,
       dir.file("img.json", R"([{"image_id":2,"category_id":1,"bbox":[0,0,3,1],"score":1}])"),
       "img.json: [0].image_id: expected the id of an image of the ground truth, got 2"},
  };
  const std::size_t before = dir.count_entries();
  for (const Bad& b : bad) {
    EvalCommandArgs a;
    a.gt = b.gt;
    a.dets = b.dets;
    a.json_out = dir.path("out.json");
    a.plots_dir = dir.path("plots");
    const CliRun r = run_cli(a);
    EXPECT_EQ(r.code, 1) << b.expect;
    EXPECT_NE(r.err.find(b.expect), std::string::npos) << "got: " << r.err;
    EXPECT_TRUE(r.out.empty());
    EXPECT_EQ(dir.count_entries(), before) << "an output was written for " << b.expect;
  }
  // Unwritable JSON output: error, no partial file.
  EvalCommandArgs a;
  a.gt = good_gt;
  a.dets = good_dets;
  a.json_out = dir.path("no_such_dir/out.json");
  const CliRun r = run_cli(a);
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("out.json: cannot open for writing"), std::string::npos) << r.err;
}

#ifdef ANOMNOVIC_EXE
TEST(CocoCli, ExecutableExitCodes) {
  TempDir dir;
  const RefCase c = reference_cases()[1];
  const std::string gt = dir.file("gt.json", coco_gt_to_json(c.gt));
  const std::string dets = dir.file("dets.json", coco_detections_to_json(c.dets));
  const std::string bad = dir.file("bad.json", "{");
  const std::string exe = ANOMNOVIC_EXE;
  const std::string log = dir.path("log.txt");
  const int ok = std::system(
      (exe + " eval --gt '" + gt + "' --dets '" + dets + "' > '" + log + "' 2>&1").c_str());
  EXPECT_EQ(ok, 0) << read_all(log);
  EXPECT_NE(read_all(log).find("maxDets=100 ] = 0.802"), std::string::npos) << read_all(log);
  const std::string out_json = dir.path("out.json");
  const int fail = std::system((exe + " eval --gt '" + bad + "' --dets '" + dets + "' --json '" +
                                out_json + "' > '" + log + "' 2>&1")
                                   .c_str());
  EXPECT_NE(fail, 0);
  EXPECT_NE(read_all(log).find("bad.json: not valid JSON"), std::string::npos) << read_all(log);
  EXPECT_FALSE(fs::exists(out_json));
}
#endif

}  // namespace
}  // namespace anomnovic::component
