// test_bench_report: the bench statistics (percentiles of known samples, numpy's "linear"
// method) and the shared report module (table, JSON pieces, PNG plots).
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <vector>

#include "report.hpp"
#include "stats.hpp"

namespace fs = std::filesystem;
using anomnovic::bench::nice_ticks;
using anomnovic::bench::percentile_sorted;
using anomnovic::bench::PlotOptions;
using anomnovic::bench::StageRow;
using anomnovic::bench::summarize;
using anomnovic::bench::Summary;

namespace {

class TempDir {
 public:
  TempDir() {
    path_ = fs::temp_directory_path() /
            ("anomnovic_test_bench_report_" + std::to_string(getpid()) + "_" +
             ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~TempDir() { fs::remove_all(path_); }
  std::string file(const std::string& name) const { return (path_ / name).string(); }

 private:
  fs::path path_;
};

// A PNG that decodes to w x h and is not one flat colour.
void expect_png(const std::string& path, int w, int h) {
  ASSERT_TRUE(fs::exists(path)) << path;
  EXPECT_GT(fs::file_size(path), 1000u) << path;
  const cv::Mat m = cv::imread(path, cv::IMREAD_COLOR);
  ASSERT_FALSE(m.empty()) << path;
  EXPECT_EQ(m.cols, w);
  EXPECT_EQ(m.rows, h);
  cv::Scalar mean, stddev;
  cv::meanStdDev(m, mean, stddev);
  EXPECT_GT(stddev[0] + stddev[1] + stddev[2], 5.0) << path << " is (nearly) one colour";
}

}  // namespace

// numpy.percentile(x, q) (method "linear") of these samples, computed by hand:
// x = [1..10] (given unsorted), h = q/100 * 9.
TEST(BenchStats, PercentilesOfKnownSamples) {
  const Summary s = summarize({7, 3, 10, 1, 5, 2, 9, 4, 8, 6});
  EXPECT_EQ(s.n, 10u);
  EXPECT_DOUBLE_EQ(s.min, 1.0);
  EXPECT_DOUBLE_EQ(s.max, 10.0);
  EXPECT_DOUBLE_EQ(s.p50, 5.5);   // h = 4.5
  EXPECT_DOUBLE_EQ(s.p90, 9.1);   // h = 8.1 -> 9 + 0.1
  EXPECT_DOUBLE_EQ(s.p99, 9.91);  // h = 8.91
  EXPECT_DOUBLE_EQ(s.mean, 5.5);
  const std::vector<double> sorted = {0, 10, 20, 30, 40};
  EXPECT_DOUBLE_EQ(percentile_sorted(sorted, 0.0), 0.0);
  EXPECT_DOUBLE_EQ(percentile_sorted(sorted, 1.0), 40.0);
  EXPECT_DOUBLE_EQ(percentile_sorted(sorted, 0.25), 10.0);   // exact rank
  EXPECT_DOUBLE_EQ(percentile_sorted(sorted, 0.375), 15.0);  // h = 1.5
  EXPECT_DOUBLE_EQ(percentile_sorted({42}, 0.99), 42.0);
  const Summary e = summarize({});
  EXPECT_EQ(e.n, 0u);
  EXPECT_EQ(e.p99, 0.0);
}

TEST(BenchStats, P99OfHundredSamplesInterpolatesTheTopTwo) {
  std::vector<double> v;
  for (int i = 100; i >= 1; --i) v.push_back(i);  // 1..100
  const Summary s = summarize(v);
  EXPECT_NEAR(s.p99, 99.01, 1e-12);  // h = 98.01: 99 + 0.01 * (100 - 99)
  EXPECT_NEAR(s.p90, 90.1, 1e-12);
  EXPECT_NEAR(s.p50, 50.5, 1e-12);
}

TEST(BenchReport, NiceTicksCoverTheRangeInRoundSteps) {
  const std::vector<double> t = nice_ticks(0.37, 9.2, 5);
  ASSERT_GE(t.size(), 3u);
  EXPECT_LE(t.front(), 0.37);
  EXPECT_GE(t.back(), 9.2);
  EXPECT_DOUBLE_EQ(t[1] - t[0], 2.0);
  const std::vector<double> f = nice_ticks(3.0, 3.0);  // degenerate range still gives an axis
  ASSERT_GE(f.size(), 2u);
  EXPECT_LT(f.front(), f.back());
}

TEST(BenchReport, TablePrintsEveryStageAndTheRatio) {
  std::vector<StageRow> rows(2);
  rows[0].name = "mae";
  rows[0].ms = summarize({2, 2, 2});
  rows[0].has_baseline = true;
  rows[0].baseline_ms = summarize({5, 5, 5});
  rows[1].name = "localize";
  rows[1].ms = summarize({1});
  char buf[4096] = {};
  std::FILE* f = fmemopen(buf, sizeof(buf) - 1, "w");
  ASSERT_NE(f, nullptr);
  anomnovic::bench::print_stage_table(f, "pipeline", rows);
  std::fclose(f);
  const std::string s(buf);
  EXPECT_NE(s.find("== pipeline =="), std::string::npos) << s;
  EXPECT_NE(s.find("mae"), std::string::npos) << s;
  EXPECT_NE(s.find("localize"), std::string::npos) << s;
  EXPECT_NE(s.find("2.50x"), std::string::npos) << s;
  const nlohmann::json j = anomnovic::bench::stage_rows_json(rows);
  ASSERT_EQ(j.size(), 2u);
  EXPECT_EQ(j[0]["stage"], "mae");
  EXPECT_DOUBLE_EQ(j[0]["ratio_baseline_over_ours_p50"].get<double>(), 2.5);
  EXPECT_FALSE(j[1].contains("baseline_ms"));
}

TEST(BenchReport, JsonHeaderHasMachineAndPlacement) {
  const auto t = anomnovic::bench::current_thread_placement("caller");
  EXPECT_FALSE(t.affinity.empty());
  EXPECT_EQ(t.policy, "SCHED_OTHER");
  const nlohmann::json j = anomnovic::bench::report_json("pipeline", "avx2", {t});
  EXPECT_EQ(j["bench"], "pipeline");
  EXPECT_EQ(j["machine"]["isa"], "avx2");
  EXPECT_GE(j["machine"]["cores_online"].get<int>(), 1);
  ASSERT_EQ(j["thread_placement"].size(), 1u);
  EXPECT_EQ(j["thread_placement"][0]["role"], "caller");
  EXPECT_FALSE(j["thread_placement"][0]["pinned"].get<bool>());
  TempDir d;
  ASSERT_TRUE(anomnovic::bench::write_json(d.file("a.json"), j));
  std::ifstream in(d.file("a.json"));
  EXPECT_EQ(nlohmann::json::parse(in), j);
  const auto bad = anomnovic::bench::write_json(d.file("no/such/dir/a.json"), j);
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("no/such/dir/a.json"), std::string::npos);
}

TEST(BenchReport, PlotsAreNonEmptyPngsOfTheRequestedSize) {
  TempDir d;
  std::vector<double> samples;
  for (int i = 0; i < 500; ++i) samples.push_back(5.0 + 0.01 * (i % 37) + (i % 97 == 0 ? 3 : 0));
  PlotOptions o;
  o.title = "total latency";
  o.budget_ms = 7.5;
  ASSERT_TRUE(anomnovic::bench::plot_histogram(d.file("h.png"), samples, o));
  expect_png(d.file("h.png"), 900, 540);

  PlotOptions b;
  b.width = 640;
  b.height = 400;
  const double inf = std::numeric_limits<double>::infinity();
  ASSERT_TRUE(anomnovic::bench::plot_histogram_buckets(d.file("b.png"), {0, 1, 2, 4, 8, inf},
                                                       {0, 10, 30, 5, 2}, b));
  expect_png(d.file("b.png"), 640, 400);

  ASSERT_TRUE(anomnovic::bench::plot_stacked_bar(d.file("s.png"), {"preprocess", "mae", "localize"},
                                                 {"anomnovic", "libtorch"},
                                                 {{0.5, 4.0, 0.3}, {0.5, 9.0, 0.3}}, o));
  expect_png(d.file("s.png"), 900, 540);

  std::vector<double> other(samples.rbegin(), samples.rend());
  ASSERT_TRUE(anomnovic::bench::plot_timeline(
      d.file("t.png"), {{"anomnovic", samples, {}}, {"libtorch", other, {}}}, o));
  expect_png(d.file("t.png"), 900, 540);
  ASSERT_TRUE(anomnovic::bench::plot_histogram(d.file("one.png"), {3.0}, b));
  expect_png(d.file("one.png"), 640, 400);
}

TEST(BenchReport, BadPlotInputIsNamed) {
  TempDir d;
  PlotOptions o;
  auto r = anomnovic::bench::plot_histogram(d.file("h.png"), {}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("h.png: no samples"), std::string::npos);
  r = anomnovic::bench::plot_histogram_buckets(d.file("b.png"), {0, 1}, {1, 2}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("2 bucket edges for 2 counts"), std::string::npos)
      << r.error().message;
  r = anomnovic::bench::plot_histogram_buckets(d.file("b.png"), {0, 2, 1}, {1, 2}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("not ascending"), std::string::npos);
  r = anomnovic::bench::plot_stacked_bar(d.file("s.png"), {"a", "b"}, {"x"}, {{1.0}}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("bar 'x' has 1 values for 2 stages"), std::string::npos);
  r = anomnovic::bench::plot_timeline(d.file("t.png"), {{"a", {1.0, NAN}, {}}}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("non-finite"), std::string::npos);
  o.width = 10;
  r = anomnovic::bench::plot_histogram(d.file("h.png"), {1.0}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("plot size 10x540"), std::string::npos);
  o.width = 900;
  r = anomnovic::bench::plot_histogram(d.file("no/dir/h.png"), {1.0}, o);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("no/dir/h.png"), std::string::npos);
  EXPECT_FALSE(fs::exists(d.file("h.png")));
}
