// report.cpp: see report.hpp.
#include "report.hpp"

#include <pthread.h>
#include <sched.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "machine.hpp"

namespace anomnovic::bench {

using runtime::make_error;
using runtime::Result;
using runtime::Status;

// ---- table -----------------------------------------------------------------------------------

void print_stage_table(std::FILE* out, const std::string& title,
                       const std::vector<StageRow>& rows) {
  bool any_base = false;
  std::size_t w = 5;
  for (const StageRow& r : rows) {
    any_base = any_base || r.has_baseline;
    w = std::max(w, r.name.size());
  }
  const int nw = static_cast<int>(w);
  std::fprintf(out, "== %s ==\n", title.c_str());
  std::fprintf(out, "%-*s %9s %9s %9s %9s %9s %9s %7s", nw, "stage", "min ms", "p50 ms", "p90 ms",
               "p99 ms", "max ms", "mean ms", "n");
  if (any_base) std::fprintf(out, " %11s %7s", "base p50 ms", "ratio");
  std::fprintf(out, "\n");
  for (const StageRow& r : rows) {
    const Summary& s = r.ms;
    std::fprintf(out, "%-*s %9.3f %9.3f %9.3f %9.3f %9.3f %9.3f %7zu", nw, r.name.c_str(), s.min,
                 s.p50, s.p90, s.p99, s.max, s.mean, s.n);
    if (any_base) {
      if (r.has_baseline) {
        if (s.p50 > 0) {
          std::fprintf(out, " %11.3f %6.2fx", r.baseline_ms.p50, r.baseline_ms.p50 / s.p50);
        } else {
          std::fprintf(out, " %11.3f %7s", r.baseline_ms.p50, "-");
        }
      } else {
        std::fprintf(out, " %11s %7s", "-", "-");
      }
    }
    std::fprintf(out, "\n");
  }
}

// ---- JSON ------------------------------------------------------------------------------------

nlohmann::json summary_json(const Summary& s) {
  return {{"min_ms", s.min}, {"p50_ms", s.p50},   {"p90_ms", s.p90}, {"p99_ms", s.p99},
          {"max_ms", s.max}, {"mean_ms", s.mean}, {"n", s.n}};
}

nlohmann::json stage_rows_json(const std::vector<StageRow>& rows) {
  nlohmann::json a = nlohmann::json::array();
  for (const StageRow& r : rows) {
    nlohmann::json e = {{"stage", r.name}, {"ms", summary_json(r.ms)}};
    if (r.has_baseline) {
      e["baseline_ms"] = summary_json(r.baseline_ms);
      e["ratio_baseline_over_ours_p50"] =
          r.ms.p50 > 0 ? nlohmann::json(r.baseline_ms.p50 / r.ms.p50) : nlohmann::json(nullptr);
    }
    a.push_back(std::move(e));
  }
  return a;
}

namespace {
const char* policy_name(int policy) {
  switch (policy) {
    case SCHED_OTHER:
      return "SCHED_OTHER";
    case SCHED_FIFO:
      return "SCHED_FIFO";
    case SCHED_RR:
      return "SCHED_RR";
#ifdef SCHED_BATCH
    case SCHED_BATCH:
      return "SCHED_BATCH";
#endif
#ifdef SCHED_IDLE
    case SCHED_IDLE:
      return "SCHED_IDLE";
#endif
    default:
      return "unknown";
  }
}
}  // namespace

ThreadPlacement current_thread_placement(const std::string& role, int threads) {
  ThreadPlacement t;
  t.role = role;
  t.threads = threads;
  cpu_set_t set;
  CPU_ZERO(&set);
  if (pthread_getaffinity_np(pthread_self(), sizeof(set), &set) == 0) {
    for (int c = 0; c < CPU_SETSIZE; ++c) {
      if (CPU_ISSET(c, &set)) t.affinity.push_back(c);
    }
  }
  int policy = SCHED_OTHER;
  sched_param sp{};
  if (pthread_getschedparam(pthread_self(), &policy, &sp) == 0) {
    t.policy = policy_name(policy);
    t.priority = sp.sched_priority;
  } else {
    t.policy = "unknown";
  }
  return t;
}

nlohmann::json thread_placement_json(const std::vector<ThreadPlacement>& threads) {
  nlohmann::json a = nlohmann::json::array();
  for (const ThreadPlacement& t : threads) {
    a.push_back({{"role", t.role},
                 {"threads", t.threads},
                 {"pinned", !t.cpus.empty()},
                 {"cpus", t.cpus},
                 {"affinity", t.affinity},
                 {"policy", t.policy},
                 {"priority", t.priority}});
  }
  return a;
}

nlohmann::json report_json(const std::string& bench, const std::string& isa,
                           const std::vector<ThreadPlacement>& threads) {
  nlohmann::json j;
  j["bench"] = bench;
  j["machine"] = machine_facts(isa);
  j["thread_placement"] = thread_placement_json(threads);
  return j;
}

Result write_json(const std::string& path, const nlohmann::json& j) {
  std::ofstream out(path);
  if (!out) return make_error(Status::kIoError, path + ": cannot open for writing");
  out << j.dump(2) << "\n";
  out.close();
  if (!out) return make_error(Status::kIoError, path + ": write failed");
  return {};
}

// ---- plots -----------------------------------------------------------------------------------

std::vector<double> nice_ticks(double lo, double hi, int target) {
  if (!std::isfinite(lo) || !std::isfinite(hi)) return {};
  if (hi < lo) std::swap(lo, hi);
  if (hi - lo < 1e-12) {
    const double pad = std::max(std::fabs(lo) * 0.05, 1e-6);
    lo -= pad;
    hi += pad;
  }
  target = std::max(target, 2);
  const double raw = (hi - lo) / target;
  const double mag = std::pow(10.0, std::floor(std::log10(raw)));
  double step = mag;
  for (double m : {1.0, 2.0, 5.0, 10.0}) {
    step = m * mag;
    if (step >= raw) break;
  }
  const double first = std::floor(lo / step) * step;
  std::vector<double> t;
  for (double v = first; v < hi + step * 0.999; v += step) {
    t.push_back(std::fabs(v) < step * 1e-9 ? 0.0 : v);
    if (t.size() > 1000) break;
  }
  if (t.size() < 2) t.push_back(first + step);
  return t;
}

namespace {

const cv::Scalar kBlack(0, 0, 0);
const cv::Scalar kGrid(225, 225, 225);
const cv::Scalar kRed(40, 40, 220);
// Tableau-like palette (BGR).
const cv::Scalar kPalette[] = {{180, 119, 31},  {14, 127, 255}, {44, 160, 44},   {40, 39, 214},
                               {189, 103, 148}, {75, 86, 140},  {194, 119, 227}, {127, 127, 127},
                               {34, 189, 188},  {207, 190, 23}};
constexpr int kFont = cv::FONT_HERSHEY_SIMPLEX;
constexpr double kScale = 0.45;

cv::Scalar color(std::size_t i) { return kPalette[i % (sizeof(kPalette) / sizeof(kPalette[0]))]; }

std::string tick_label(double v, double step) {
  const int dec = std::clamp(static_cast<int>(-std::floor(std::log10(step) + 1e-9)), 0, 6);
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%.*f", dec, v);
  return buf;
}

cv::Size text_size(const std::string& s, double scale = kScale) {
  int base = 0;
  return cv::getTextSize(s, kFont, scale, 1, &base);
}

void text(cv::Mat& img, const std::string& s, cv::Point p, double scale = kScale,
          cv::Scalar c = kBlack) {
  cv::putText(img, s, p, kFont, scale, c, 1, cv::LINE_AA);
}

// Text rotated 90 degrees counter-clockwise with its centre at `centre`.
void vertical_text(cv::Mat& img, const std::string& s, cv::Point centre) {
  const cv::Size ts = text_size(s);
  cv::Mat t(ts.height + 8, ts.width + 4, CV_8UC3, cv::Scalar(255, 255, 255));
  text(t, s, {2, ts.height + 3});
  cv::Mat r;
  cv::rotate(t, r, cv::ROTATE_90_COUNTERCLOCKWISE);
  cv::Rect roi(centre.x - r.cols / 2, centre.y - r.rows / 2, r.cols, r.rows);
  roi &= cv::Rect(0, 0, img.cols, img.rows);
  if (roi.width > 0 && roi.height > 0) {
    r(cv::Rect(0, 0, roi.width, roi.height)).copyTo(img(roi));
  }
}

void dashed_line(cv::Mat& img, cv::Point a, cv::Point b, cv::Scalar c, int thickness = 2) {
  const double len = std::hypot(b.x - a.x, b.y - a.y);
  const int n = std::max(1, static_cast<int>(len / 8));
  for (int i = 0; i < n; i += 2) {
    const double t0 = static_cast<double>(i) / n, t1 = std::min(1.0, (i + 1.0) / n);
    cv::line(img,
             {a.x + static_cast<int>((b.x - a.x) * t0), a.y + static_cast<int>((b.y - a.y) * t0)},
             {a.x + static_cast<int>((b.x - a.x) * t1), a.y + static_cast<int>((b.y - a.y) * t1)},
             c, thickness, cv::LINE_AA);
  }
}

// A plot area with linear x and y axes; data -> pixel mapping, axes, ticks and labels.
struct Axes {
  cv::Mat img;
  cv::Rect area;  // the plotting rectangle, pixels
  double x0 = 0, x1 = 1, y0 = 0, y1 = 1;
  std::vector<double> xt, yt;

  Axes(const PlotOptions& o, int right_margin) {
    img = cv::Mat(o.height, o.width, CV_8UC3, cv::Scalar(255, 255, 255));
    const int left = 78, top = 36, bottom = 52;
    area = cv::Rect(left, top, std::max(10, o.width - left - right_margin),
                    std::max(10, o.height - top - bottom));
  }
  // Sets the ranges to nice ticks covering [xl, xh] x [yl, yh]; x_ticks=false: no x ticks
  // (categorical axes label themselves).
  void set_range(double xl, double xh, double yl, double yh, bool x_ticks = true) {
    if (x_ticks) {
      xt = nice_ticks(xl, xh, std::max(3, area.width / 110));
      x0 = xt.front();
      x1 = xt.back();
    } else {
      x0 = xl;
      x1 = xh;
    }
    yt = nice_ticks(yl, yh, std::max(3, area.height / 70));
    y0 = yt.front();
    y1 = yt.back();
  }
  int px(double x) const {
    return area.x + static_cast<int>(std::lround((x - x0) / (x1 - x0) * area.width));
  }
  int py(double y) const {
    return area.y + area.height - static_cast<int>(std::lround((y - y0) / (y1 - y0) * area.height));
  }
  void draw_grid_and_ticks() {
    for (double v : yt) {
      const int y = py(v);
      cv::line(img, {area.x, y}, {area.x + area.width, y}, kGrid, 1);
      cv::line(img, {area.x - 5, y}, {area.x, y}, kBlack, 1);
      const std::string s = tick_label(v, yt.size() > 1 ? yt[1] - yt[0] : 1.0);
      const cv::Size ts = text_size(s);
      text(img, s, {area.x - 8 - ts.width, y + ts.height / 2});
    }
    for (double v : xt) {
      const int x = px(v);
      cv::line(img, {x, area.y}, {x, area.y + area.height}, kGrid, 1);
      cv::line(img, {x, area.y + area.height}, {x, area.y + area.height + 5}, kBlack, 1);
      const std::string s = tick_label(v, xt.size() > 1 ? xt[1] - xt[0] : 1.0);
      const cv::Size ts = text_size(s);
      text(img, s, {x - ts.width / 2, area.y + area.height + 8 + ts.height});
    }
  }
  void draw_frame_and_labels(const PlotOptions& o) {
    cv::rectangle(img, area, kBlack, 1);
    if (!o.title.empty()) {
      const cv::Size ts = text_size(o.title, 0.6);
      text(img, o.title, {std::max(4, (img.cols - ts.width) / 2), 24}, 0.6);
    }
    if (!o.x_label.empty()) {
      const cv::Size ts = text_size(o.x_label);
      text(img, o.x_label, {area.x + (area.width - ts.width) / 2, img.rows - 10});
    }
    if (!o.y_label.empty()) vertical_text(img, o.y_label, {14, area.y + area.height / 2});
  }
  void legend(const std::vector<std::string>& names, int x) {
    int y = area.y + 4;
    for (std::size_t i = 0; i < names.size(); ++i) {
      cv::rectangle(img, cv::Rect(x, y, 14, 14), color(i), cv::FILLED);
      text(img, names[i], {x + 20, y + 12});
      y += 22;
    }
  }
};

Result check_size(const std::string& path, const PlotOptions& o) {
  if (o.width < 200 || o.height < 150 || o.width > 10000 || o.height > 10000) {
    return make_error(Status::kInvalidArgument, path + ": plot size " + std::to_string(o.width) +
                                                    "x" + std::to_string(o.height) +
                                                    " (expected 200..10000 x 150..10000)");
  }
  return {};
}

Result check_finite(const std::string& path, const std::vector<double>& v, const char* what) {
  for (double x : v) {
    if (!std::isfinite(x)) {
      return make_error(Status::kInvalidArgument, path + ": " + what + " holds a non-finite value");
    }
  }
  return {};
}

Result save(const std::string& path, const cv::Mat& img) {
  try {
    if (!cv::imwrite(path, img)) {
      return make_error(Status::kIoError, path + ": cannot write the PNG");
    }
  } catch (const cv::Exception& e) {
    return make_error(Status::kIoError, path + ": cannot write the PNG (" + e.what() + ")");
  }
  return {};
}

// Draws bars [edge_i, edge_i+1) with heights counts on a prepared Axes.
void draw_bars(Axes& ax, const std::vector<double>& edges, const std::vector<double>& counts) {
  for (std::size_t i = 0; i < counts.size(); ++i) {
    if (counts[i] <= 0) continue;
    const int xa = ax.px(edges[i]), xb = std::max(ax.px(edges[i + 1]), xa + 1);
    const int y = ax.py(counts[i]);
    cv::rectangle(ax.img, cv::Rect(xa, y, xb - xa, ax.py(0) - y), color(0), cv::FILLED);
    if (xb - xa > 3) {
      cv::rectangle(ax.img, cv::Rect(xa, y, xb - xa, ax.py(0) - y), cv::Scalar(120, 70, 20), 1);
    }
  }
}

void marker(Axes& ax, double x, const std::string& label, cv::Scalar c, int row) {
  if (x < ax.x0 || x > ax.x1) return;
  const int px = ax.px(x);
  dashed_line(ax.img, {px, ax.area.y}, {px, ax.area.y + ax.area.height}, c, 2);
  const cv::Size ts = text_size(label);
  int tx = px + 4;
  if (tx + ts.width > ax.area.x + ax.area.width) tx = px - 4 - ts.width;
  text(ax.img, label, {tx, ax.area.y + 16 + 18 * row}, kScale, c);
}

std::string ms_label(const char* what, double v) {
  char buf[64];
  std::snprintf(buf, sizeof(buf), "%s %.3g ms", what, v);
  return buf;
}

}  // namespace

Result plot_histogram(const std::string& path, const std::vector<double>& samples_ms,
                      PlotOptions opt, int bins) {
  if (auto r = check_size(path, opt); !r) return r;
  if (samples_ms.empty()) return make_error(Status::kInvalidArgument, path + ": no samples");
  if (auto r = check_finite(path, samples_ms, "the samples"); !r) return r;
  if (bins < 1 || bins > 10000) {
    return make_error(Status::kInvalidArgument,
                      path + ": bins " + std::to_string(bins) + " (expected 1..10000)");
  }
  const Summary s = summarize(samples_ms);
  double lo = s.min, hi = s.max;
  if (hi - lo < 1e-9) {
    lo -= 0.5 * std::max(1e-3, std::fabs(lo) * 0.01);
    hi += 0.5 * std::max(1e-3, std::fabs(hi) * 0.01);
  }
  std::vector<double> edges(bins + 1), counts(bins, 0.0);
  for (int i = 0; i <= bins; ++i) edges[i] = lo + (hi - lo) * i / bins;
  for (double v : samples_ms) {
    int b = static_cast<int>((v - lo) / (hi - lo) * bins);
    counts[std::clamp(b, 0, bins - 1)] += 1;
  }
  if (opt.y_label.empty()) opt.y_label = "frames";
  Axes ax(opt, 24);
  double xh = hi;
  if (opt.budget_ms > 0) xh = std::max(xh, opt.budget_ms);
  const double xl = opt.budget_ms > 0 ? std::min(lo, opt.budget_ms) : lo;
  ax.set_range(xl, xh, 0, std::max(5.0, *std::max_element(counts.begin(), counts.end()) * 1.1));
  ax.draw_grid_and_ticks();
  draw_bars(ax, edges, counts);
  marker(ax, s.p50, ms_label("p50", s.p50), cv::Scalar(30, 30, 30), 0);
  marker(ax, s.p99, ms_label("p99", s.p99), cv::Scalar(0, 110, 200), 1);
  if (opt.budget_ms > 0) marker(ax, opt.budget_ms, ms_label("budget", opt.budget_ms), kRed, 2);
  ax.draw_frame_and_labels(opt);
  return save(path, ax.img);
}

Result plot_histogram_buckets(const std::string& path, const std::vector<double>& edges_ms,
                              const std::vector<std::uint64_t>& counts, PlotOptions opt) {
  if (auto r = check_size(path, opt); !r) return r;
  if (counts.empty() || edges_ms.size() != counts.size() + 1) {
    return make_error(Status::kInvalidArgument,
                      path + ": " + std::to_string(edges_ms.size()) + " bucket edges for " +
                          std::to_string(counts.size()) +
                          " counts (expected counts + 1 edges, at least one bucket)");
  }
  std::vector<double> edges = edges_ms;
  bool overflow = false;
  if (std::isinf(edges.back()) && edges.back() > 0) {
    if (edges.size() < 3) {
      return make_error(Status::kInvalidArgument,
                        path + ": an overflow bucket needs at least one finite bucket before it");
    }
    overflow = true;
    edges.back() = edges[edges.size() - 2] + (edges[edges.size() - 2] - edges[edges.size() - 3]);
  }
  if (auto r = check_finite(path, edges, "the bucket edges"); !r) return r;
  for (std::size_t i = 1; i < edges.size(); ++i) {
    if (!(edges[i] > edges[i - 1])) {
      return make_error(Status::kInvalidArgument,
                        path + ": bucket edges not ascending at index " + std::to_string(i));
    }
  }
  // Only the occupied range (plus one bucket each side) is drawn.
  std::size_t first = 0, last = counts.size() - 1;
  while (first < counts.size() && counts[first] == 0) ++first;
  if (first == counts.size()) {
    first = 0;
  } else {
    while (counts[last] == 0) --last;
    first = first > 0 ? first - 1 : 0;
    last = std::min(last + 1, counts.size() - 1);
  }
  std::vector<double> e(edges.begin() + first, edges.begin() + last + 2);
  std::vector<double> c;
  std::uint64_t total = 0;
  double cmax = 0;
  for (std::size_t i = first; i <= last; ++i) {
    c.push_back(static_cast<double>(counts[i]));
    cmax = std::max(cmax, c.back());
  }
  for (std::uint64_t n : counts) total += n;
  if (opt.y_label.empty()) opt.y_label = "count";
  Axes ax(opt, 24);
  double xl = e.front(), xh = e.back();
  if (opt.budget_ms > 0) {
    xl = std::min(xl, opt.budget_ms);
    xh = std::max(xh, opt.budget_ms);
  }
  ax.set_range(xl, xh, 0, std::max(5.0, cmax * 1.1));  // integer count ticks
  ax.draw_grid_and_ticks();
  draw_bars(ax, e, c);
  if (overflow && last == counts.size() - 1 && counts.back() > 0) {
    char buf[64];
    std::snprintf(buf, sizeof(buf), ">= %.3g ms", edges_ms[edges_ms.size() - 2]);
    const int x = ax.px(e[e.size() - 2]);
    text(ax.img, buf, {x, ax.py(c.back()) - 6});
  }
  if (opt.budget_ms > 0) marker(ax, opt.budget_ms, ms_label("budget", opt.budget_ms), kRed, 0);
  char nb[48];
  std::snprintf(nb, sizeof(nb), "n = %llu", static_cast<unsigned long long>(total));
  text(ax.img, nb, {ax.area.x + 6, ax.area.y + 16});
  ax.draw_frame_and_labels(opt);
  return save(path, ax.img);
}

Result plot_stacked_bar(const std::string& path, const std::vector<std::string>& stage_names,
                        const std::vector<std::string>& bar_labels,
                        const std::vector<std::vector<double>>& values_ms, PlotOptions opt) {
  if (auto r = check_size(path, opt); !r) return r;
  if (stage_names.empty() || bar_labels.empty() || values_ms.size() != bar_labels.size()) {
    return make_error(Status::kInvalidArgument,
                      path + ": " + std::to_string(values_ms.size()) + " value rows for " +
                          std::to_string(bar_labels.size()) + " bars and " +
                          std::to_string(stage_names.size()) +
                          " stages (expected one row per bar, at least one bar and stage)");
  }
  double ymax = 0;
  for (std::size_t b = 0; b < values_ms.size(); ++b) {
    if (values_ms[b].size() != stage_names.size()) {
      return make_error(Status::kInvalidArgument,
                        path + ": bar '" + bar_labels[b] + "' has " +
                            std::to_string(values_ms[b].size()) + " values for " +
                            std::to_string(stage_names.size()) + " stages");
    }
    if (auto r = check_finite(path, values_ms[b], "a bar"); !r) return r;
    double sum = 0;
    for (double v : values_ms[b]) {
      if (v < 0) return make_error(Status::kInvalidArgument, path + ": negative stage time");
      sum += v;
    }
    ymax = std::max(ymax, sum);
  }
  if (opt.budget_ms > 0) ymax = std::max(ymax, opt.budget_ms);
  if (opt.y_label.empty()) opt.y_label = opt.x_label.empty() ? "ms" : opt.x_label;
  opt.x_label.clear();
  std::size_t legend_w = 0;
  for (const std::string& s : stage_names) {
    legend_w = std::max(legend_w, static_cast<std::size_t>(text_size(s).width));
  }
  const int right = static_cast<int>(legend_w) + 50;
  Axes ax(opt, std::min(right, opt.width / 2));
  const double nb = static_cast<double>(bar_labels.size());
  ax.set_range(0, nb, 0, ymax > 0 ? ymax * 1.05 : 1.0, false);
  ax.draw_grid_and_ticks();
  for (std::size_t b = 0; b < bar_labels.size(); ++b) {
    const int xa = ax.px(b + 0.2), xb = ax.px(b + 0.8);
    double acc = 0;
    for (std::size_t s = 0; s < stage_names.size(); ++s) {
      const double v = values_ms[b][s];
      if (v <= 0) continue;
      const int yt = ax.py(acc + v), yb = ax.py(acc);
      cv::rectangle(ax.img, cv::Rect(xa, yt, xb - xa, std::max(1, yb - yt)), color(s), cv::FILLED);
      acc += v;
    }
    char tot[48];
    std::snprintf(tot, sizeof(tot), "%.3g ms", acc);
    const cv::Size ts = text_size(tot);
    text(ax.img, tot, {(xa + xb - ts.width) / 2, ax.py(acc) - 5});
    const cv::Size ls = text_size(bar_labels[b]);
    text(ax.img, bar_labels[b],
         {(xa + xb - ls.width) / 2, ax.area.y + ax.area.height + 10 + ls.height});
  }
  if (opt.budget_ms > 0) {
    const int y = ax.py(opt.budget_ms);
    dashed_line(ax.img, {ax.area.x, y}, {ax.area.x + ax.area.width, y}, kRed, 2);
    text(ax.img, ms_label("budget", opt.budget_ms), {ax.area.x + 6, y - 5}, kScale, kRed);
  }
  ax.draw_frame_and_labels(opt);
  ax.legend(stage_names, ax.area.x + ax.area.width + 12);
  return save(path, ax.img);
}

Result plot_timeline(const std::string& path, const std::vector<Series>& series, PlotOptions opt) {
  if (auto r = check_size(path, opt); !r) return r;
  if (series.empty()) return make_error(Status::kInvalidArgument, path + ": no series");
  double xl = std::numeric_limits<double>::infinity(), xh = -xl, yh = 0, yl = xl;
  bool index_x = true;
  for (const Series& s : series) {
    if (s.y_ms.empty()) {
      return make_error(Status::kInvalidArgument, path + ": series '" + s.name + "' is empty");
    }
    if (!s.x.empty() && s.x.size() != s.y_ms.size()) {
      return make_error(Status::kInvalidArgument,
                        path + ": series '" + s.name + "' has " + std::to_string(s.x.size()) +
                            " x values for " + std::to_string(s.y_ms.size()) + " y values");
    }
    if (auto r = check_finite(path, s.y_ms, "a series"); !r) return r;
    if (auto r = check_finite(path, s.x, "a series' x"); !r) return r;
    index_x = index_x && s.x.empty();
    for (std::size_t i = 0; i < s.y_ms.size(); ++i) {
      const double x = s.x.empty() ? static_cast<double>(i) : s.x[i];
      xl = std::min(xl, x);
      xh = std::max(xh, x);
      yl = std::min(yl, s.y_ms[i]);
      yh = std::max(yh, s.y_ms[i]);
    }
  }
  if (opt.budget_ms > 0) yh = std::max(yh, opt.budget_ms);
  if (opt.x_label == "latency (ms)") opt.x_label = index_x ? "frame" : "";
  if (opt.y_label.empty()) opt.y_label = "latency (ms)";
  std::vector<std::string> names;
  std::size_t legend_w = 0;
  for (const Series& s : series) {
    names.push_back(s.name);
    legend_w = std::max(legend_w, static_cast<std::size_t>(text_size(s.name).width));
  }
  Axes ax(opt, std::min(static_cast<int>(legend_w) + 50, opt.width / 2));
  ax.set_range(xl, xh > xl ? xh : xl + 1, std::min(0.0, yl), yh > 0 ? yh * 1.05 : 1.0);
  ax.draw_grid_and_ticks();
  cv::Mat clip = ax.img(ax.area);
  for (std::size_t k = 0; k < series.size(); ++k) {
    const Series& s = series[k];
    std::vector<cv::Point> pts;
    pts.reserve(s.y_ms.size());
    for (std::size_t i = 0; i < s.y_ms.size(); ++i) {
      const double x = s.x.empty() ? static_cast<double>(i) : s.x[i];
      pts.emplace_back(ax.px(x) - ax.area.x, ax.py(s.y_ms[i]) - ax.area.y);
    }
    if (pts.size() == 1) {
      cv::circle(clip, pts[0], 3, color(k), cv::FILLED, cv::LINE_AA);
    } else {
      cv::polylines(clip, pts, false, color(k), 1, cv::LINE_AA);
    }
  }
  if (opt.budget_ms > 0) {
    const int y = ax.py(opt.budget_ms);
    dashed_line(ax.img, {ax.area.x, y}, {ax.area.x + ax.area.width, y}, kRed, 2);
    text(ax.img, ms_label("budget", opt.budget_ms), {ax.area.x + 6, y - 5}, kScale, kRed);
  }
  ax.draw_frame_and_labels(opt);
  ax.legend(names, ax.area.x + ax.area.width + 12);
  return save(path, ax.img);
}

}  // namespace anomnovic::bench
