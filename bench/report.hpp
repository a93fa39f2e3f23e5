// report.hpp: the output format every bench shares: a human table of per-stage latency
// summaries, JSON pieces (summaries, machine facts, thread placement) and PNG plots drawn with
// OpenCV (latency histogram, per-stage stacked bar, latency over time).
//
//   std::vector<StageRow> rows = {{"preprocess", summarize(pre_ms)}, {"total", summarize(tot)}};
//   print_stage_table(stdout, "anomnovic", rows);
//   nlohmann::json j = report_json("pipeline", "avx512", {current_thread_placement("caller")});
//   j["stages"] = stage_rows_json(rows);
//   if (auto r = write_json("out.json", j); !r) report(r.error().message);
//   plot_histogram("hist.png", tot, {.title = "total latency"});
//
// Every plot function writes one PNG (cv::imwrite) of PlotOptions::width x height pixels and
// returns an error naming the file when it cannot (or when the input is empty / inconsistent).
// Times are milliseconds throughout.
#pragma once

#include <cstdint>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"
#include "stats.hpp"

namespace anomnovic::bench {

// ---- table -----------------------------------------------------------------------------------

struct StageRow {
  std::string name;  // "preprocess", "mae", ..., "total"
  Summary ms;        // summarize() of that stage's per-frame times
  // Optional: the same stage of a baseline (e.g. libtorch); printed as an extra
  // "base p50" and "ratio" (baseline p50 / ours p50) column when has_baseline.
  bool has_baseline = false;
  Summary baseline_ms{0, 0, 0, 0, 0, 0, 0};
};

// Prints a header line "== title ==" and one row per stage: name, min, p50, p90, p99, max,
// mean (ms), n; with baseline columns when any row has one (rows without show "-").
void print_stage_table(std::FILE* out, const std::string& title, const std::vector<StageRow>& rows);

// ---- JSON ------------------------------------------------------------------------------------

// {"min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms", "n"}.
nlohmann::json summary_json(const Summary& s);
// [{"stage": name, "ms": summary_json, ("baseline_ms": ..., "ratio_baseline_over_ours_p50")}].
nlohmann::json stage_rows_json(const std::vector<StageRow>& rows);

// Where one thread (or group of threads) runs.
struct ThreadPlacement {
  std::string role;                    // "caller", "mae workers", "processing", ...
  int threads = 1;                     // how many threads this entry describes
  std::vector<int> cpus;               // requested pinning, one CPU per thread; empty: not pinned
  std::vector<int> affinity;           // the CPUs the (first) thread may actually run on
  std::string policy = "SCHED_OTHER";  // SCHED_OTHER / SCHED_FIFO / SCHED_RR / SCHED_BATCH / ...
  int priority = 0;                    // sched_priority (0 for SCHED_OTHER)
};
// The calling thread's affinity mask and scheduling policy; `cpus` is left empty (the caller
// fills in what it requested).
ThreadPlacement current_thread_placement(const std::string& role, int threads = 1);
nlohmann::json thread_placement_json(const std::vector<ThreadPlacement>& threads);

// {"bench": name, "machine": machine_facts(isa), "thread_placement": [...]} — the header every
// bench's JSON starts with.
nlohmann::json report_json(const std::string& bench, const std::string& isa,
                           const std::vector<ThreadPlacement>& threads);

// Writes j (2-space indented) to path; error names the path.
runtime::Result write_json(const std::string& path, const nlohmann::json& j);

// ---- plots -----------------------------------------------------------------------------------

struct PlotOptions {
  std::string title;
  std::string x_label = "latency (ms)";
  std::string y_label;
  int width = 900;  // PNG size, pixels (>= 200 x 150)
  int height = 540;
  double budget_ms = 0;  // > 0: drawn as a red dashed line (vertical on histograms, horizontal
                         // on timelines and stacked bars)
};

// "Nice" axis ticks covering [lo, hi]: steps of 1, 2 or 5 x 10^k, about `target` of them;
// returns the tick values (first <= lo, last >= hi).
std::vector<double> nice_ticks(double lo, double hi, int target = 6);

// Histogram of samples in `bins` equal-width bins between min and max; vertical lines mark
// p50 and p99 (labelled). y: frame count.
runtime::Result plot_histogram(const std::string& path, const std::vector<double>& samples_ms,
                               PlotOptions opt, int bins = 40);

// Histogram from fixed buckets: edges_ms has counts.size() + 1 ascending edges; bucket i covers
// [edges_ms[i], edges_ms[i+1]). The last edge may be +infinity (overflow bucket): it is drawn
// as one more bucket of the previous width, labelled ">= edge".
runtime::Result plot_histogram_buckets(const std::string& path, const std::vector<double>& edges_ms,
                                       const std::vector<std::uint64_t>& counts, PlotOptions opt);

// One stacked bar per entry of bar_labels (e.g. "anomnovic p50", "libtorch p50"):
// values_ms[bar][stage] stacked bottom-up in stage order, a legend of stage_names.
runtime::Result plot_stacked_bar(const std::string& path,
                                 const std::vector<std::string>& stage_names,
                                 const std::vector<std::string>& bar_labels,
                                 const std::vector<std::vector<double>>& values_ms,
                                 PlotOptions opt);

// Latency over time: each series is one line (sample index on x unless x_values is given, e.g.
// seconds since start), with a legend.
struct Series {
  std::string name;
  std::vector<double> y_ms;
  std::vector<double> x;  // empty: 0, 1, 2, ... (x_label "frame")
};
runtime::Result plot_timeline(const std::string& path, const std::vector<Series>& series,
                              PlotOptions opt);

}  // namespace anomnovic::bench
