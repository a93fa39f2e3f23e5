// `anomnovic bench dds` (bench/bench_dds.cpp) end to end, short: a tiny random MAE, synthesized
// 96x72 frames, `anomnovic play` as a separate process on UDP loopback. The run completes, every
// phase x variant received frames, the JSON has the documented fields (counts, percentiles from
// the histogram, calibration, machine facts, SCHED_FIFO status), the JSON validates against
// bench/schema/bench_dds.schema.json (python3 jsonschema) and the schema rejects a report without
// a required field, and the plots are written;
// --fail-over-budget exits 3 with a budget no frame can meet and 2 without a budget. Domain 223
// (the bench's topics carry its process id).
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

#include "json_schema.hpp"
#include "random_mae.hpp"
#include "run_command.hpp"
#include "test_frames.hpp"

namespace {

namespace fs = std::filesystem;

const std::string kSchema =
    std::string(ANOMNOVIC_SOURCE_DIR) + "/bench/schema/bench_dds.schema.json";

void check_runs(const nlohmann::json& j, const std::string& output);

class BenchDdsTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ =
        (fs::temp_directory_path() / ("anomnovic_bench_dds_" + std::to_string(getpid()))).string();
    ASSERT_TRUE(anomnovic::testing::write_random_mae(anomnovic::testing::tiny_mae_config(),
                                                     dir_ + "/model", 9));
  }
  void TearDown() override { fs::remove_all(dir_); }
  // Validates a JSON file against the schema with python3 jsonschema; exit code 0 = valid.
  anomnovic::testing::RunResult validate(const std::string& json_path) const {
    return anomnovic::testing::validate_json_schema(dir_, kSchema, json_path);
  }
  std::string bench(const std::string& args) const {
    return std::string(ANOMNOVIC_CLI_PATH) + " bench dds --model " + dir_ +
           "/model --size 96x72 --domain 223 " + args;
  }
  std::string dir_;
};

TEST_F(BenchDdsTest, ShortRunReceivesFramesAndWritesJsonAndPlots) {
  const auto r = anomnovic::testing::run_command(
      bench("--variants plain --rate 20 --duration 1 --calibration 1 --max-rate 60 --json " + dir_ +
            "/dds.json --plots " + dir_ + "/plots"));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("p99.9 ms"), std::string::npos) << r.output;  // the table
  std::ifstream in(dir_ + "/dds.json");
  ASSERT_TRUE(in) << r.output;
  const nlohmann::json j = nlohmann::json::parse(in);
  EXPECT_EQ(j["bench"], "dds");
  ASSERT_TRUE(j.contains("machine"));
  EXPECT_TRUE(j["machine"].is_object());
  EXPECT_GT(j["calibration"]["processing_ms"]["p50_ms"].get<double>(), 0.0);
  EXPECT_GT(j["calibration"]["sustainable_rate_hz"].get<double>(), 0.0);
  EXPECT_LE(j["calibration"]["overload_rate_hz"].get<double>(), 60.0);
  ASSERT_EQ(j["runs"].size(), 2u) << "nominal, overload";
  EXPECT_EQ(j["runs"][0]["phase"], "nominal");
  EXPECT_EQ(j["runs"][0]["rate_hz"], 20.0);
  EXPECT_EQ(j["runs"][1]["phase"], "overload");
  EXPECT_EQ(j["runs"][1]["rate_hz"], j["calibration"]["overload_rate_hz"]);
  check_runs(j, r.output);
  // --baseline libtorch (the default): the same frames in-process, ours vs libtorch.
  const nlohmann::json& b = j["baseline"];
  EXPECT_EQ(b["engine"], "libtorch");
  ASSERT_TRUE(b.contains("ours_processing_ms")) << b.dump();
  EXPECT_GT(b["ours_processing_ms"]["p50_ms"].get<double>(), 0.0);
  EXPECT_EQ(b["ours_processing_ms"]["n"], 30);
  if (b["available"].get<bool>()) {
    EXPECT_GT(b["libtorch_processing_ms"]["p50_ms"].get<double>(), 0.0);
    EXPECT_NEAR(b["ratio_libtorch_over_ours_p50"].get<double>(),
                b["libtorch_processing_ms"]["p50_ms"].get<double>() /
                    b["ours_processing_ms"]["p50_ms"].get<double>(),
                1e-9);
    EXPECT_NE(r.output.find("processing p50 ours / libtorch / ratio"), std::string::npos)
        << r.output;
  } else {
    EXPECT_TRUE(b.contains("reason")) << b.dump();
  }
  const auto v = validate(dir_ + "/dds.json");
  EXPECT_EQ(v.exit_code, 0) << v.output;
  // The schema can fail: without a phase's p99, or with a negative count, it does not validate.
  nlohmann::json bad = j;
  bad["runs"][1]["latency_ms"].erase("p99_ms");
  std::ofstream(dir_ + "/bad.json") << bad.dump();
  const auto vb = validate(dir_ + "/bad.json");
  EXPECT_NE(vb.exit_code, 0) << vb.output;
  EXPECT_NE(vb.output.find("'p99_ms' is a required property"), std::string::npos) << vb.output;
  nlohmann::json bad2 = j;
  bad2["runs"][0]["frames_dropped"] = -1;
  std::ofstream(dir_ + "/bad2.json") << bad2.dump();
  const auto vb2 = validate(dir_ + "/bad2.json");
  EXPECT_NE(vb2.exit_code, 0) << vb2.output;
  EXPECT_NE(vb2.output.find("frames_dropped"), std::string::npos) << vb2.output;
  for (const char* f : {"dds-nominal-plain-histogram.png", "dds-overload-plain-histogram.png",
                        "dds-nominal-timeline.png", "dds-overload-timeline.png"}) {
    EXPECT_GT(fs::file_size(fs::path(dir_) / "plots" / f), 1000u) << f;
  }
}

// Every run of a bench JSON has the documented fields and received frames.
void check_runs(const nlohmann::json& j, const std::string& output) {
  SCOPED_TRACE(output);
  for (const auto& run : j["runs"]) {
    SCOPED_TRACE(run.dump().substr(0, 400));
    for (const char* k :
         {"phase", "variant", "rate_hz", "frames_published", "frames_received", "frames_processed",
          "frames_dropped", "frames_rejected", "detections_received", "latency_ms", "sched_fifo",
          "cpu_pinning", "thread_placement", "health_at_end"}) {
      EXPECT_TRUE(run.contains(k)) << k;
    }
    EXPECT_FALSE(run.contains("error"));
    EXPECT_GT(run["frames_published"].get<long long>(), 0);
    EXPECT_GT(run["frames_received"].get<long long>(), 0);
    EXPECT_GT(run["detections_received"].get<long long>(), 0);
    EXPECT_LE(run["frames_received"].get<long long>(), run["frames_published"].get<long long>());
    EXPECT_EQ(run["frames_received"].get<long long>(), run["frames_processed"].get<long long>() +
                                                           run["frames_dropped"].get<long long>() +
                                                           run["frames_rejected"].get<long long>());
    const auto& l = run["latency_ms"];
    EXPECT_EQ(l["n"], run["detections_received"]);
    EXPECT_GT(l["p50_ms"].get<double>(), 0.0);
    EXPECT_LE(l["p50_ms"].get<double>(), l["p90_ms"].get<double>());
    EXPECT_LE(l["p90_ms"].get<double>(), l["p99_ms"].get<double>());
    EXPECT_LE(l["p99_ms"].get<double>(), l["p99_9_ms"].get<double>());
    EXPECT_LE(l["p99_9_ms"].get<double>(), l["max_ms"].get<double>());
    const std::string fifo = run["sched_fifo"];
    if (run["variant"] == "plain") {
      EXPECT_EQ(fifo, "off");
      EXPECT_EQ(run["cpu_pinning"], "off");
    } else {
      EXPECT_TRUE(fifo.rfind("on (priority", 0) == 0 || fifo == "unavailable: not permitted")
          << fifo;
      EXPECT_TRUE(run["cpu_pinning"].is_array());
    }
  }
}

// The pinned + SCHED_FIFO variant (SCHED_FIFO on, or reported unavailable), and a budget no
// frame can meet: exit 3. Nominal only, so no calibration run.
TEST_F(BenchDdsTest, PinnedFifoAndFailOverBudget) {
  const auto over = anomnovic::testing::run_command(
      bench("--phases nominal --variants pinned+fifo --rate 20 --duration 0.5 --budget-ms 0.001 "
            "--fail-over-budget --json " +
            dir_ + "/over.json"));
  EXPECT_EQ(over.exit_code, 3) << over.output;
  EXPECT_NE(over.output.find("OVER BUDGET"), std::string::npos) << over.output;
  std::ifstream in(dir_ + "/over.json");
  ASSERT_TRUE(in) << over.output;
  const nlohmann::json j = nlohmann::json::parse(in);
  EXPECT_TRUE(j["calibration"].is_null());
  ASSERT_EQ(j["runs"].size(), 1u);
  EXPECT_EQ(j["runs"][0]["variant"], "pinned+fifo");
  check_runs(j, over.output);
  EXPECT_EQ(j["budget"]["latency_budget_ms"], 0.001);
  EXPECT_EQ(j["budget"]["over_budget"], true);
  EXPECT_EQ(j["budget"]["nominal_p99_ms"], j["runs"][0]["latency_ms"]["p99_ms"]);
  EXPECT_TRUE(j["runs"][0]["degraded_seen"].is_boolean());
  // calibration null, the pinned+fifo run's sched_fifo "on (priority 50)" or "unavailable: ...".
  const auto v = validate(dir_ + "/over.json");
  EXPECT_EQ(v.exit_code, 0) << v.output;
  // Whichever SCHED_FIFO case this machine gave, the other one validates too; others do not.
  nlohmann::json other = j;
  const std::string fifo = j["runs"][0]["sched_fifo"];
  other["runs"][0]["sched_fifo"] =
      fifo.rfind("on (", 0) == 0 ? "unavailable: not permitted" : "on (priority 50)";
  std::ofstream(dir_ + "/other.json") << other.dump();
  const auto vo = validate(dir_ + "/other.json");
  EXPECT_EQ(vo.exit_code, 0) << vo.output;
  other["runs"][0]["sched_fifo"] = "sometimes";
  std::ofstream(dir_ + "/other.json") << other.dump();
  const auto vs = validate(dir_ + "/other.json");
  EXPECT_NE(vs.exit_code, 0) << vs.output;
  EXPECT_NE(vs.output.find("sched_fifo"), std::string::npos) << vs.output;
  const auto none = anomnovic::testing::run_command(bench("--fail-over-budget"));
  EXPECT_EQ(none.exit_code, 2) << none.output;
  EXPECT_NE(none.output.find("--fail-over-budget: no budget"), std::string::npos) << none.output;
  const auto bad = anomnovic::testing::run_command(bench("--variants turbo"));
  EXPECT_EQ(bad.exit_code, 2) << bad.output;
  EXPECT_NE(bad.output.find("--variants: expected plain, pinned, fifo or pinned+fifo, got 'turbo'"),
            std::string::npos);
}

}  // namespace
