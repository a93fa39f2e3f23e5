// test_bench_pipeline (bench-smoke): `anomnovic-bench pipeline` on a tiny random MAE completes,
// reports zero heap allocations per frame, writes plots and a JSON that validates against
// bench/schema/bench_pipeline.schema.json (python3 jsonschema), and the schema rejects a report
// without a required field; the budget exit code; bad input is named.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <string>

#include "anomnovic/component/localize.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "json_schema.hpp"
#include "random_mae.hpp"
#include "run_command.hpp"
#include "test_frames.hpp"
#include "tiny_classifier.hpp"

namespace fs = std::filesystem;
using anomnovic::testing::run_command;

namespace {

const std::string kBench = ANOMNOVIC_BENCH_PATH;
const std::string kSchema =
    std::string(ANOMNOVIC_SOURCE_DIR) + "/bench/schema/bench_pipeline.schema.json";

class BenchPipeline : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("anomnovic_test_bench_pipeline_" + std::to_string(getpid()) + "_" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    model_ = (dir_ / "model").string();
    ASSERT_TRUE(
        anomnovic::testing::write_random_mae(anomnovic::testing::tiny_mae_config(), model_, 7));
    anomnovic::component::LocalizeConfig lc;
    anomnovic::testing::loose_localize(lc);
    std::ofstream(model_ + "/localize.json") << anomnovic::component::localize_config_to_json(lc);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }

  // Validates a JSON file against the schema with python3 jsonschema; exit code 0 = valid.
  anomnovic::testing::RunResult validate(const std::string& json_path) const {
    return anomnovic::testing::validate_json_schema(dir_.string(), kSchema, json_path);
  }

  fs::path dir_;
  std::string model_;
};

nlohmann::json read_json(const std::string& p) {
  std::ifstream in(p);
  return nlohmann::json::parse(in);
}

const nlohmann::json* stage(const nlohmann::json& j, const std::string& name) {
  for (const auto& s : j["stages"]) {
    if (s["stage"] == name) return &s;
  }
  return nullptr;
}

}  // namespace

TEST_F(BenchPipeline, TinyModelRunCompletesWithZeroAllocationsAndValidJson) {
  const auto r =
      run_command(kBench + " pipeline --model " + model_ +
                  " --size 320x240 --frames 30 --warmup 3 --block 7 --baseline none --json " +
                  path("out.json") + " --plots " + path("plots"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("heap allocations per frame"), std::string::npos) << r.output;
#ifdef ANOMNOVIC_BENCH_WITH_DDS
  EXPECT_NE(r.output.find("decodes with the generated type"), std::string::npos) << r.output;
#endif
  const nlohmann::json j = read_json(path("out.json"));
  EXPECT_EQ(j["bench"], "pipeline");
  EXPECT_EQ(j["allocations_per_frame"].get<double>(), 0.0);
  EXPECT_EQ(j["allocations_total"].get<std::uint64_t>(), 0u);
  EXPECT_EQ(j["config"]["frames"], 30);
  EXPECT_EQ(j["config"]["frame_width"], 320);
  EXPECT_EQ(j["total_samples_ms"].size(), 30u);
  EXPECT_GT(j["frames_per_second"].get<double>(), 0.0);
  EXPECT_GT(j["boxes_per_frame_mean"].get<double>(), 0.0);  // loose thresholds find the blob
  for (const char* s : {"preprocess", "mae", "localize", "publish_prep", "total"}) {
    const nlohmann::json* e = stage(j, s);
    ASSERT_NE(e, nullptr) << s;
    EXPECT_EQ((*e)["ms"]["n"], 30) << s;
    EXPECT_GT((*e)["ms"]["max_ms"].get<double>(), 0.0) << s;
    EXPECT_LE((*e)["ms"]["p50_ms"].get<double>(), (*e)["ms"]["p99_ms"].get<double>()) << s;
  }
  // total = process() + publish-prep, so it is at least the MAE's time.
  EXPECT_GE((*stage(j, "total"))["ms"]["p50_ms"].get<double>(),
            (*stage(j, "mae"))["ms"]["p50_ms"].get<double>());
  EXPECT_EQ(j["baseline"]["available"], false);
  EXPECT_EQ(j["budget"]["budget_ms"], nullptr);
  for (const char* png : {"histogram.png", "stages.png", "timeline.png"}) {
    const cv::Mat m = cv::imread(path("plots") + "/" + png);
    ASSERT_FALSE(m.empty()) << png;
    EXPECT_EQ(m.cols, 900) << png;
    EXPECT_EQ(m.rows, 540) << png;
  }
  const auto v = validate(path("out.json"));
  EXPECT_EQ(v.exit_code, 0) << v.output;

  // The schema can fail: a report without a required field does not validate.
  nlohmann::json bad = j;
  bad.erase("allocations_per_frame");
  std::ofstream(path("bad.json")) << bad.dump();
  const auto vb = validate(path("bad.json"));
  EXPECT_NE(vb.exit_code, 0) << vb.output;
  EXPECT_NE(vb.output.find("allocations_per_frame"), std::string::npos) << vb.output;
  nlohmann::json bad2 = j;
  bad2["stages"][0]["ms"].erase("p99_ms");
  std::ofstream(path("bad2.json")) << bad2.dump();
  const auto vb2 = validate(path("bad2.json"));
  EXPECT_NE(vb2.exit_code, 0) << vb2.output;
  EXPECT_NE(vb2.output.find("p99_ms"), std::string::npos) << vb2.output;
}

#ifdef ANOMNOVIC_BENCH_WITH_DDS  // --config: the component's YAML parser is in the DDS library
TEST_F(BenchPipeline, ConfigFileAndImagesFolder) {
  fs::create_directories(path("frames"));
  for (int i = 0; i < 3; ++i) {
    const auto px = anomnovic::testing::blob_frame_rgb(200, 150, 10 + i);
    cv::Mat rgb(150, 200, CV_8UC3, const_cast<std::uint8_t*>(px.data())), bgr;
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
    ASSERT_TRUE(cv::imwrite(path("frames") + "/f" + std::to_string(i) + ".png", bgr));
  }
  std::ofstream(path("node.yaml")) << "model: {mae: model}\n"
                                      "pipeline: {max_frame_width: 256, max_frame_height: 192, "
                                      "threads: 1}\n"
                                      "localize: {table_threshold: 0.3, anomaly_threshold: 0.3, "
                                      "recon_threshold: 0.3, min_area: 4}\n";
  const auto r = run_command(kBench + " pipeline --config " + path("node.yaml") + " --images " +
                             path("frames") + " --frames 9 --warmup 1 --baseline none --json " +
                             path("c.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json j = read_json(path("c.json"));
  EXPECT_EQ(j["config"]["config_file"], path("node.yaml"));
  EXPECT_EQ(j["config"]["frame_width"], 200);
  EXPECT_NE(j["config"]["frames_source"].get<std::string>().find("3 of 3 files"),
            std::string::npos);
  EXPECT_EQ(j["allocations_per_frame"].get<double>(), 0.0);
  EXPECT_EQ(validate(path("c.json")).exit_code, 0);

  // A frame above the config's maximum is named with both sizes.
  std::ofstream(path("small.yaml")) << "model: {mae: model}\n"
                                       "pipeline: {max_frame_width: 100, max_frame_height: 100}\n";
  const auto s = run_command(kBench + " pipeline --config " + path("small.yaml") + " --images " +
                             path("frames") + " --frames 2 --baseline none");
  EXPECT_EQ(s.exit_code, 1) << s.output;
  EXPECT_NE(s.output.find("f0.png: 200x150 is larger than"), std::string::npos) << s.output;
  EXPECT_NE(s.output.find("(100x100)"), std::string::npos) << s.output;

  // The config's health.latency_budget_ms is the budget when --budget-ms is not given.
  std::ofstream(path("budget.yaml")) << "model: {mae: model}\n"
                                        "pipeline: {max_frame_width: 256, max_frame_height: 192}\n"
                                        "health: {latency_budget_ms: 0.000001}\n";
  const auto b = run_command(kBench + " pipeline --config " + path("budget.yaml") + " --images " +
                             path("frames") + " --frames 3 --baseline none --fail-over-budget");
  EXPECT_EQ(b.exit_code, 3) << b.output;
  EXPECT_NE(b.output.find("OVER BUDGET"), std::string::npos) << b.output;
}
#endif

TEST_F(BenchPipeline, FailOverBudgetExitsThree) {
  const std::string base = kBench + " pipeline --model " + model_ +
                           " --size 160x120 --frames 10 --warmup 1 --baseline none";
  const auto over =
      run_command(base + " --budget-ms 0.000001 --fail-over-budget --json " + path("over.json"));
  EXPECT_EQ(over.exit_code, 3) << over.output;
  EXPECT_NE(over.output.find("OVER BUDGET"), std::string::npos) << over.output;
  const nlohmann::json j = read_json(path("over.json"));
  EXPECT_TRUE(j["budget"]["over_budget"].get<bool>());
  EXPECT_EQ(validate(path("over.json")).exit_code, 0);
  const auto within = run_command(base + " --budget-ms 100000 --fail-over-budget");
  EXPECT_EQ(within.exit_code, 0) << within.output;
  // Over budget without --fail-over-budget is reported but not a failure.
  EXPECT_EQ(run_command(base + " --budget-ms 0.000001").exit_code, 0);
}

TEST_F(BenchPipeline, BadModelOrFramesAreNamed) {
  auto r = run_command(kBench + " pipeline --baseline none");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.output.find("give --config FILE or --model DIR"), std::string::npos) << r.output;
  r = run_command(kBench + " pipeline --model " + path("nope") + " --size 64x64 --baseline none");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find(path("nope")), std::string::npos) << r.output;
  r = run_command(kBench + " pipeline --model " + model_ + " --images " + path("none") +
                  " --baseline none");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("--images " + path("none") + ": not a folder"), std::string::npos)
      << r.output;
  r = run_command(kBench + " pipeline --model " + model_ + " --video " + path("none.avi") +
                  " --baseline none");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("no such file"), std::string::npos) << r.output;
}

TEST_F(BenchPipeline, BadOptionsAreNamed) {
  auto r = run_command(kBench + " pipeline --model " + model_ + " --size 64by64 --baseline none");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.output.find("--size: expected WxH"), std::string::npos) << r.output;
  r = run_command(kBench + " pipeline --model " + model_ + " --fail-over-budget --baseline none");
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.output.find("--fail-over-budget needs a budget"), std::string::npos) << r.output;
  r = run_command(kBench + " pipeline --model " + model_ + " --size 64x64 --frames 2 --json " +
                  path("no/dir/x.json") + " --baseline none");
  EXPECT_EQ(r.exit_code, 1);
  EXPECT_NE(r.output.find("no/dir/x.json"), std::string::npos) << r.output;
}

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
TEST_F(BenchPipeline, LibtorchBaselineSameWeightsGivesRatiosAndMatchingBoxes) {
  const auto r = run_command(kBench + " pipeline --model " + model_ +
                             " --size 320x240 --frames 10 --warmup 2 --block 5 --baseline "
                             "libtorch --json " +
                             path("t.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json j = read_json(path("t.json"));
  EXPECT_EQ(j["baseline"]["available"], true);
  EXPECT_EQ(j["allocations_per_frame"].get<double>(), 0.0);  // counted in our frames only
  for (const char* s : {"preprocess", "mae", "localize", "total"}) {
    const nlohmann::json* e = stage(j, s);
    ASSERT_NE(e, nullptr) << s;
    ASSERT_TRUE(e->contains("baseline_ms")) << s;
    EXPECT_EQ((*e)["baseline_ms"]["n"], 10) << s;
    EXPECT_GT((*e)["ratio_baseline_over_ours_p50"].get<double>(), 0.0) << s;
  }
  EXPECT_FALSE(stage(j, "publish_prep")->contains("baseline_ms"));
  const nlohmann::json& m = j["baseline"]["box_match"];
  EXPECT_EQ(m["frames_compared"], 10);
  ASSERT_GT(m["ours_boxes"].get<int>(), 0);
  // Same weights, same localizer; only the resize differs (OpenCV INTER_AREA vs ours, which can
  // differ by 1/255 at integer ratios): nearly every box must match.
  EXPECT_GE(m["matched"].get<double>(), 0.8 * m["ours_boxes"].get<double>()) << m.dump();
  EXPECT_GE(m["matched"].get<double>(), 0.8 * m["baseline_boxes"].get<double>()) << m.dump();
  EXPECT_EQ(j["baseline"]["classifier"], "not available: no classifier stage configured");
  EXPECT_EQ(validate(path("t.json")).exit_code, 0);
}
#endif

TEST_F(BenchPipeline, ClassifierStagesAreTimedWithoutAllocations) {
  ASSERT_TRUE(anomnovic::testing::write_tiny_classifier(ANOMNOVIC_FIXTURES_DIR, path("cls"), 5));
  const auto r =
      run_command(kBench + " pipeline --model " + model_ + " --classifier " + path("cls") +
                  " --size 320x240 --frames 8 --warmup 2 --baseline none --json " + path("k.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
#ifdef ANOMNOVIC_BENCH_WITH_DDS
  // Publish-prep's CDR carries the nouns as class_id (checked by decoding it).
  EXPECT_NE(r.output.find("decodes with the generated type"), std::string::npos) << r.output;
#endif
  const nlohmann::json j = read_json(path("k.json"));
  EXPECT_TRUE(j["config"]["classifier_configured"].get<bool>());
  for (const char* s : {"crops", "tower", "decoder"}) {
    const nlohmann::json* e = stage(j, s);
    ASSERT_NE(e, nullptr) << s;
    EXPECT_EQ((*e)["ms"]["n"], 8) << s;
    EXPECT_GT((*e)["ms"]["min_ms"].get<double>(), 0.0) << s;  // boxes every frame: always run
  }
  EXPECT_EQ(j["allocations_per_frame"].get<double>(), 0.0);
  EXPECT_EQ(validate(path("k.json")).exit_code, 0);
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  // libtorch: our Cropper on our boxes, the tower (training/torch_clip), NOVIC's beam search in
  // libtorch on its embeddings: every classifier stage and the total have a baseline.
  const auto t =
      run_command(kBench + " pipeline --model " + model_ + " --classifier " + path("cls") +
                  " --size 320x240 --frames 4 --warmup 1 --json " + path("kt.json"));
  ASSERT_EQ(t.exit_code, 0) << t.output;
  const nlohmann::json jt = read_json(path("kt.json"));
  for (const char* s : {"crops", "tower", "decoder", "total"}) {
    const nlohmann::json* e = stage(jt, s);
    ASSERT_NE(e, nullptr) << s;
    ASSERT_TRUE(e->contains("baseline_ms")) << s << ": " << e->dump();
    EXPECT_EQ((*e)["baseline_ms"]["n"], 4) << s;
    EXPECT_GT((*e)["baseline_ms"]["min_ms"].get<double>(), 0.0) << s;
    EXPECT_GT((*e)["ratio_baseline_over_ours_p50"].get<double>(), 0.0) << s;
  }
  // The baseline total adds its classifier stages to its MAE path.
  const nlohmann::json& bt = (*stage(jt, "total"))["baseline_ms"];
  const nlohmann::json& bd = (*stage(jt, "decoder"))["baseline_ms"];
  EXPECT_GE(bt["min_ms"].get<double>(), bd["min_ms"].get<double>());
  // Same weights, crops and guide trie: the top-1 nouns must mostly agree.
  const nlohmann::json& tm = jt["baseline"]["top1_match"];
  ASSERT_GT(tm["crops_compared"].get<int>(), 0) << jt["baseline"].dump();
  EXPECT_GE(tm["same_top1_noun"].get<double>(), 0.75 * tm["crops_compared"].get<double>())
      << tm.dump();
  EXPECT_NE(t.output.find("top-1 noun libtorch vs ours"), std::string::npos) << t.output;
  EXPECT_EQ(jt["allocations_per_frame"].get<double>(), 0.0);
  EXPECT_EQ(validate(path("kt.json")).exit_code, 0);
#endif
}

TEST_F(BenchPipeline, VideoFramesAndPinning) {
  {
    cv::VideoWriter w(path("v.avi"), cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10,
                      cv::Size(160, 120));
    ASSERT_TRUE(w.isOpened());
    for (int i = 0; i < 5; ++i) {
      const auto px = anomnovic::testing::blob_frame_rgb(160, 120, 20 + i);
      cv::Mat rgb(120, 160, CV_8UC3, const_cast<std::uint8_t*>(px.data())), bgr;
      cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
      w.write(bgr);
    }
  }
  const auto r = run_command(kBench + " pipeline --model " + model_ + " --video " + path("v.avi") +
                             " --frames 6 --warmup 1 --threads 1 --cpus 0 --baseline none --json " +
                             path("v.json"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json j = read_json(path("v.json"));
  EXPECT_NE(j["config"]["frames_source"].get<std::string>().find("first 5 frames"),
            std::string::npos)
      << j["config"]["frames_source"];
  EXPECT_EQ(j["config"]["frame_width"], 160);
  EXPECT_EQ(j["config"]["cpus"], nlohmann::json::array({0}));
  const nlohmann::json& t = j["thread_placement"][0];
  EXPECT_TRUE(t["pinned"].get<bool>());
  EXPECT_EQ(t["affinity"], nlohmann::json::array({0}));  // the caller really runs on CPU 0 only
  EXPECT_EQ(j["allocations_per_frame"].get<double>(), 0.0);
  std::ofstream(path("not_a_video.avi")) << "no video here";
  const auto bad = run_command(kBench + " pipeline --model " + model_ + " --video " +
                               path("not_a_video.avi") + " --baseline none");
  EXPECT_EQ(bad.exit_code, 1) << bad.output;
  EXPECT_NE(bad.output.find("not_a_video.avi"), std::string::npos) << bad.output;
}
