// bench_dds.cpp: `anomnovic bench dds`, see bench_dds.hpp and bench/README.md.
#include "bench_dds.hpp"

#include <dirent.h>
#include <fastrtps/attributes/LibrarySettingsAttributes.h>
#include <fastrtps/xmlparser/XMLProfileManager.h>
#include <fcntl.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/component/node_config.hpp"
#include "anomnovic/component/ros_qos.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "anomnovic/runtime/worker_pool.hpp"
#include "bench_pipeline.hpp"
#include "histogram.hpp"
#include "report.hpp"
#include "stats.hpp"
#include "test_frames.hpp"
#include "torch_baseline.hpp"
#include "vision_msgs/msg/Detection2DArrayPubSubTypes.h"

extern char** environ;

namespace anomnovic::bench {

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using component::DetectorNode;
using component::HealthState;
using component::NodeConfig;
using component::NodeCounters;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;

const char* kTag = "anomnovic bench dds";

struct Args {
  std::string config;
  std::string model;
  std::string images;
  std::string size = "640x480";  // synthesized frames
  int synth_frames = 8;
  double rate = 5.0;
  double duration_s = 10.0;
  double calibration_s = 3.0;
  double max_rate = 1000.0;
  int threads = 1;
  std::string cpus;  // the pinned variants' CPUs; empty: the last `threads` CPUs we may use
  int fifo_priority = 50;
  std::string phases = "nominal,overload";
  std::string variants = "plain,pinned+fifo";
  double budget_ms = -1.0;  // < 0: the config's latency_budget_ms
  bool fail_over_budget = false;
  std::string json;
  std::string plots;
  int domain = -1;
  std::string baseline = "libtorch";
};

// The in-process processing comparison after the DDS runs (bench pipeline's baseline).
constexpr int kBaselineFrames = 30;
constexpr int kBaselineWarmup = 3;
constexpr int kBaselineBlock = 5;

double wall_s() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

std::vector<std::string> split(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

// The shipped model: ./models/workspace-mae-s, else beside the build tree
// (<exe>/../../models, the source root of build-*/bin), else an install's share/anomnovic.
std::string default_model() {
  const std::string exe = component::executable_dir();
  for (const std::string& d :
       {std::string("models/workspace-mae-s"), exe + "/../../models/workspace-mae-s",
        exe + "/../share/anomnovic/models/workspace-mae-s"}) {
    std::error_code ec;
    if (fs::is_regular_file(fs::path(d) / "config.json", ec)) {
      return fs::path(d).lexically_normal().string();
    }
  }
  return "";
}

// ---- the node's processing times, from its FrameObserver (processing thread, no allocation) --

struct ProcTimes {
  static constexpr std::size_t kCap = 1 << 16;
  std::vector<float> ms = std::vector<float>(kCap);
  std::atomic<std::size_t> n{0};
  static void on_frame(void* ctx, const component::Detections& d, std::int32_t,
                       std::uint32_t) noexcept {
    auto* self = static_cast<ProcTimes*>(ctx);
    const std::size_t k = self->n.load(std::memory_order_relaxed);
    if (k < kCap) self->ms[k] = d.times.total_ms;
    self->n.store(k + 1, std::memory_order_release);
  }
  std::vector<double> values() const {
    const std::size_t k = std::min(n.load(std::memory_order_acquire), kCap);
    return std::vector<double>(ms.begin(), ms.begin() + static_cast<std::ptrdiff_t>(k));
  }
};

// ---- the detections reader (Fast DDS listener thread) ---------------------------------------

struct DetectionsListener : public dds::DataReaderListener {
  std::mutex mu;
  LatencyHistogram hist;
  std::vector<double> t_s, lat_ms;  // receipt time since the run's start, latency
  double t0 = 0.0;
  std::atomic<std::uint64_t> n{0};
  void on_data_available(dds::DataReader* r) override {
    vision_msgs::msg::Detection2DArray d;
    dds::SampleInfo info;
    while (r->take_next_sample(&d, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      const double now = wall_s();
      const double stamp = d.header().stamp().sec() + d.header().stamp().nanosec() * 1e-9;
      const double ms = (now - stamp) * 1e3;
      std::lock_guard<std::mutex> lock(mu);
      hist.record(ms);
      t_s.push_back(now - t0);
      lat_ms.push_back(ms);
      n.fetch_add(1, std::memory_order_release);
    }
  }
};

// ---- SCHED_FIFO, thread placement ---------------------------------------------------------

// Sets the calling thread's policy; "" when done, else why not ("unavailable: not permitted").
std::string set_fifo(bool on, int priority) {
  sched_param sp{};
  sp.sched_priority = on ? priority : 0;
  const int rc = pthread_setschedparam(pthread_self(), on ? SCHED_FIFO : SCHED_OTHER, &sp);
  if (rc == 0) return "";
  if (rc == EPERM) return "unavailable: not permitted";
  return std::string("unavailable: ") + std::strerror(rc);
}

std::string policy_name(int p) {
  switch (p) {
    case SCHED_OTHER:
      return "SCHED_OTHER";
    case SCHED_FIFO:
      return "SCHED_FIFO";
    case SCHED_RR:
      return "SCHED_RR";
    case SCHED_BATCH:
      return "SCHED_BATCH";
    case SCHED_IDLE:
      return "SCHED_IDLE";
    default:
      return "policy " + std::to_string(p);
  }
}

// Every thread of this process grouped by name, policy, priority and affinity.
std::vector<ThreadPlacement> process_threads() {
  std::map<std::string, ThreadPlacement> groups;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator("/proc/self/task", ec)) {
    const pid_t tid = static_cast<pid_t>(std::atoi(e.path().filename().c_str()));
    if (tid <= 0) continue;
    std::string name;
    std::ifstream(e.path() / "comm") >> name;
    const int pol = sched_getscheduler(tid);
    sched_param sp{};
    sched_getparam(tid, &sp);
    cpu_set_t set;
    CPU_ZERO(&set);
    std::vector<int> aff;
    if (sched_getaffinity(tid, sizeof(set), &set) == 0) {
      for (int c = 0; c < CPU_SETSIZE; ++c) {
        if (CPU_ISSET(c, &set)) aff.push_back(c);
      }
    }
    std::string key = name + "|" + std::to_string(pol) + "|" + std::to_string(sp.sched_priority);
    for (int c : aff) key += "," + std::to_string(c);
    auto it = groups.find(key);
    if (it != groups.end()) {
      ++it->second.threads;
      continue;
    }
    ThreadPlacement t;
    t.role = name;
    t.threads = 1;
    t.affinity = aff;
    t.policy = pol < 0 ? "unknown" : policy_name(pol);
    t.priority = sp.sched_priority;
    groups.emplace(key, t);
  }
  std::vector<ThreadPlacement> out;
  for (auto& [k, t] : groups) out.push_back(t);
  return out;
}

std::vector<int> allowed_cpus() {
  cpu_set_t set;
  CPU_ZERO(&set);
  std::vector<int> out;
  if (sched_getaffinity(0, sizeof(set), &set) != 0) return out;
  for (int c = 0; c < CPU_SETSIZE; ++c) {
    if (CPU_ISSET(c, &set)) out.push_back(c);
  }
  return out;
}

// ---- the player process -------------------------------------------------------------------

struct Player {
  pid_t pid = -1;
  std::string log;  // its stderr
};

runtime::Expected<Player> spawn_play(const std::vector<std::string>& args, const std::string& log) {
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 1, "/dev/null", O_WRONLY, 0);
  posix_spawn_file_actions_addopen(&fa, 2, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  std::vector<char*> argv;
  for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  Player p;
  p.log = log;
  const int rc = posix_spawn(&p.pid, argv[0], &fa, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  if (rc != 0) {
    return runtime::make_error(runtime::Status::kIoError,
                               std::string("cannot start ") + argv[0] + ": " + std::strerror(rc));
  }
  return p;
}

// Waits for the player to exit (SIGTERM, then SIGKILL after the timeout); its exit status, or
// -1 when it had to be killed / died of a signal.
int wait_play(const Player& p, double timeout_s, const std::function<void()>& poll) {
  const auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(timeout_s);
  int status = 0;
  for (;;) {
    const pid_t r = waitpid(p.pid, &status, WNOHANG);
    if (r == p.pid) break;
    if (std::chrono::steady_clock::now() > end) {
      kill(p.pid, SIGTERM);
      std::this_thread::sleep_for(2s);
      if (waitpid(p.pid, &status, WNOHANG) != p.pid) {
        kill(p.pid, SIGKILL);
        waitpid(p.pid, &status, 0);
      }
      return -1;
    }
    poll();
    std::this_thread::sleep_for(20ms);
  }
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

// "anomnovic play: sent N frames on ..." from the player's stderr; -1 if absent.
long long play_sent(const std::string& log) {
  std::ifstream in(log);
  std::string line;
  long long n = -1;
  while (std::getline(in, line)) {
    const auto k = line.find("sent ");
    if (k == std::string::npos || line.find(" frames on ") == std::string::npos) continue;
    n = std::atoll(line.c_str() + k + 5);
  }
  return n;
}

std::string tail_of(const std::string& log) {
  std::ifstream in(log);
  std::string s((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (s.size() > 600) s = "..." + s.substr(s.size() - 600);
  return s;
}

// ---- one run: one phase x one variant -------------------------------------------------------

struct Variant {
  std::string name;
  bool pin = false;
  bool fifo = false;
};

struct RunResult {
  std::string phase;
  Variant variant;
  double rate_hz = 0.0;
  int frames_requested = 0;
  long long published = -1;
  NodeCounters counters;
  std::uint64_t detections = 0;
  LatencyHistogram hist;
  std::vector<double> t_s, lat_ms;
  std::vector<int> cpus;
  std::string fifo = "off";  // off / "on (priority P)" / "unavailable: ..."
  bool degraded_seen = false;
  HealthState end_health = HealthState::kStale;
  component::LatencySummary node_latency;
  Summary processing{0, 0, 0, 0, 0, 0, 0};
  std::vector<ThreadPlacement> threads;
  double first_detection_s = 0.0;  // player started -> first detection (discovery included)
  double wall_s = 0.0;             // the whole run, node configure to deactivate
  std::string error;
};

struct Bench {
  Args a;
  NodeConfig base;
  std::string images_dir;
  std::string tmp_dir;
  dds::DomainParticipant* participant = nullptr;
  dds::Subscriber* subscriber = nullptr;
  dds::Topic* det_topic = nullptr;

  ~Bench() {
    if (participant != nullptr) {
      participant->delete_contained_entities();
      dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
    }
    if (!tmp_dir.empty()) {
      std::error_code ec;
      fs::remove_all(tmp_dir, ec);
    }
  }

  RunResult run(const std::string& phase, const Variant& v, double rate, double duration_s) {
    RunResult r;
    const auto run_start = std::chrono::steady_clock::now();
    r.phase = phase;
    r.variant = v;
    r.rate_hz = rate;
    r.frames_requested = std::max(1, static_cast<int>(std::lround(rate * duration_s)));
    NodeConfig cfg = base;
    if (v.pin) {
      if (!a.cpus.empty()) {
        runtime::parse_cpu_list(a.cpus, &cfg.pipeline.cpus);  // checked in main
      } else {
        const std::vector<int> all = allowed_cpus();
        const int t = cfg.pipeline.threads;
        for (int i = std::max(0, static_cast<int>(all.size()) - t);
             i < static_cast<int>(all.size()); ++i) {
          cfg.pipeline.cpus.push_back(all[static_cast<std::size_t>(i)]);
        }
        while (static_cast<int>(cfg.pipeline.cpus.size()) < t && !all.empty()) {
          cfg.pipeline.cpus.push_back(all.back());
        }
      }
    } else {
      cfg.pipeline.cpus.clear();
    }
    r.cpus = cfg.pipeline.cpus;
    // SCHED_FIFO on this thread while the node makes its threads (DDS participant, MAE workers,
    // processing / publisher / diagnostics threads): they inherit it; then back to SCHED_OTHER
    // before the player is started.
    bool fifo_on = false;
    if (v.fifo) {
      const std::string e = set_fifo(true, a.fifo_priority);
      fifo_on = e.empty();
      r.fifo = fifo_on ? "on (priority " + std::to_string(a.fifo_priority) + ")" : e;
    }
    ProcTimes proc;
    auto node = DetectorNode::configure(cfg, {&ProcTimes::on_frame, &proc});
    runtime::Result act = node ? (*node)->activate() : runtime::Result{};
    if (fifo_on) set_fifo(false, 0);
    if (!node) {
      r.error = node.error().message;
      return r;
    }
    if (!act) {
      r.error = act.error().message;
      return r;
    }
    r.threads = process_threads();
    for (ThreadPlacement& t : r.threads) {
      if (t.role == "anomnovic-proc" && !cfg.pipeline.cpus.empty()) t.cpus = {cfg.pipeline.cpus[0]};
    }
    DetectionsListener listener;
    dds::DataReader* reader = subscriber->create_datareader(
        det_topic, component::ros_default_reader_qos(*subscriber, 100), &listener,
        dds::StatusMask::data_available());
    if (reader == nullptr) {
      r.error = "DDS: cannot create the detections reader";
      return r;
    }
    const auto match_end = std::chrono::steady_clock::now() + 10s;
    for (;;) {
      dds::SubscriptionMatchedStatus s;
      reader->get_subscription_matched_status(s);
      if (s.current_count > 0) break;
      if (std::chrono::steady_clock::now() > match_end) {
        r.error = "the detections reader did not match the node within 10 s";
        subscriber->delete_datareader(reader);
        return r;
      }
      std::this_thread::sleep_for(10ms);
    }
    char rate_text[32];
    std::snprintf(rate_text, sizeof(rate_text), "%.6g", rate);
    std::vector<std::string> args = {component::executable_dir() + "/anomnovic",
                                     "play",
                                     "--images",
                                     images_dir,
                                     "--rate",
                                     rate_text,
                                     "--frames",
                                     std::to_string(r.frames_requested),
                                     "--domain",
                                     std::to_string(cfg.domain_id),
                                     "--loopback",
                                     "--topic",
                                     cfg.image_topic,
                                     "--wait-match",
                                     "10"};
    if (!base.qos_profiles_file.empty()) {
      args.push_back("--qos-profiles");
      args.push_back(base.qos_profiles_file);
    }
    {
      std::lock_guard<std::mutex> lock(listener.mu);
      listener.t0 = wall_s();
    }
    const std::string log = tmp_dir + "/play-" + phase + "-" + v.name + ".log";
    auto player = spawn_play(args, log);
    if (!player) {
      r.error = player.error().message;
      subscriber->delete_datareader(reader);
      return r;
    }
    auto watch = [&] {
      if ((*node)->health() == HealthState::kDegraded) r.degraded_seen = true;
    };
    const int rc = wait_play(*player, r.frames_requested / rate + 20.0, watch);
    r.published = play_sent(log);
    if (rc != 0)
      r.error = "anomnovic play failed (status " + std::to_string(rc) + "): " + tail_of(log);
    // Drain: every frame the node took is processed, dropped or rejected and its detections
    // arrived (bounded).
    const auto drain_end = std::chrono::steady_clock::now() + 5s;
    while (std::chrono::steady_clock::now() < drain_end) {
      watch();
      const NodeCounters c = (*node)->counters();
      if (c.frames_processed + c.frames_dropped + c.rejected_total() >= c.frames_in &&
          listener.n.load() >= c.frames_processed) {
        break;
      }
      std::this_thread::sleep_for(10ms);
    }
    std::this_thread::sleep_for(100ms);  // late arrivals
    r.end_health = (*node)->health();
    r.node_latency = (*node)->latency();
    (*node)->deactivate();
    subscriber->delete_datareader(reader);
    r.counters = (*node)->counters();
    r.processing = summarize(proc.values());
    std::lock_guard<std::mutex> lock(listener.mu);
    r.hist = listener.hist;
    r.t_s = listener.t_s;
    r.lat_ms = listener.lat_ms;
    r.detections = listener.n.load();
    if (!r.t_s.empty()) r.first_detection_s = r.t_s.front();
    r.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start).count();
    if (r.error.empty() && r.detections == 0) r.error = "no detections received";
    return r;
  }
};

nlohmann::json run_json(const RunResult& r) {
  nlohmann::json j;
  j["phase"] = r.phase;
  j["variant"] = r.variant.name;
  j["rate_hz"] = r.rate_hz;
  j["frames_requested"] = r.frames_requested;
  j["frames_published"] = r.published;
  j["frames_received"] = r.counters.frames_in;
  j["frames_processed"] = r.counters.frames_processed;
  j["frames_dropped"] = r.counters.frames_dropped;
  j["frames_rejected"] = r.counters.rejected_total();
  j["publish_errors"] = r.counters.publish_errors;
  j["detections_received"] = r.detections;
  j["latency_ms"] = r.hist.to_json();
  j["processing_ms"] = summary_json(r.processing);
  j["node_receive_to_published_ms"] = {{"p50", r.node_latency.p50_ms},
                                       {"p99", r.node_latency.p99_ms},
                                       {"samples", r.node_latency.samples}};
  j["cpu_pinning"] = r.variant.pin ? nlohmann::json(r.cpus) : nlohmann::json("off");
  j["sched_fifo"] = r.variant.fifo ? r.fifo : "off";
  j["degraded_seen"] = r.degraded_seen;
  j["health_at_end"] = component::to_string(r.end_health);
  j["thread_placement"] = thread_placement_json(r.threads);
  j["first_detection_after_s"] = r.first_detection_s;
  j["run_wall_s"] = r.wall_s;
  if (!r.error.empty()) j["error"] = r.error;
  return j;
}

void print_table(const std::vector<RunResult>& runs) {
  std::printf("%-9s %-12s %8s %6s %6s %6s %6s %5s %6s %8s %8s %8s %8s %8s\n", "phase", "variant",
              "rate Hz", "pub", "recv", "proc", "drop", "rej", "dets", "p50 ms", "p90 ms", "p99 ms",
              "p99.9 ms", "max ms");
  for (const RunResult& r : runs) {
    std::printf(
        "%-9s %-12s %8.2f %6lld %6llu %6llu %6llu %5llu %6llu %8.2f %8.2f %8.2f %8.2f %8.2f\n",
        r.phase.c_str(), r.variant.name.c_str(), r.rate_hz, r.published,
        static_cast<unsigned long long>(r.counters.frames_in),
        static_cast<unsigned long long>(r.counters.frames_processed),
        static_cast<unsigned long long>(r.counters.frames_dropped),
        static_cast<unsigned long long>(r.counters.rejected_total()),
        static_cast<unsigned long long>(r.detections), r.hist.percentile(0.5),
        r.hist.percentile(0.9), r.hist.percentile(0.99), r.hist.percentile(0.999), r.hist.max_ms());
  }
  for (const RunResult& r : runs) {
    std::string pin = "off";
    if (r.variant.pin) {
      pin = "CPUs";
      for (int c : r.cpus) pin += " " + std::to_string(c);
    }
    std::printf(
        "  %s/%s: pinning %s, SCHED_FIFO %s, processing p50 %.2f ms, health %s%s, first "
        "detection %.2f s after play started, run %.1f s%s%s\n",
        r.phase.c_str(), r.variant.name.c_str(), pin.c_str(),
        r.variant.fifo ? r.fifo.c_str() : "off", r.processing.p50,
        component::to_string(r.end_health), r.degraded_seen ? " (DEGRADED seen)" : "",
        r.first_detection_s, r.wall_s, r.error.empty() ? "" : "; ERROR: ", r.error.c_str());
  }
}

runtime::Result write_plots(const std::string& dir, const std::vector<RunResult>& runs,
                            double budget_ms) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (!fs::is_directory(dir, ec)) {
    return runtime::make_error(runtime::Status::kIoError, "--plots " + dir + ": cannot create");
  }
  std::map<std::string, std::vector<Series>> timelines;
  for (const RunResult& r : runs) {
    if (r.hist.count() == 0) continue;
    // The histogram over the buckets from the first to the last non-empty one.
    const auto& c = r.hist.counts();
    int lo = 0, hi = LatencyHistogram::kBuckets - 1;
    while (lo < hi && c[static_cast<std::size_t>(lo)] == 0) ++lo;
    while (hi > lo && c[static_cast<std::size_t>(hi)] == 0) --hi;
    std::vector<double> edges;
    std::vector<std::uint64_t> counts;
    for (int b = lo; b <= hi; ++b) {
      edges.push_back(LatencyHistogram::lower_edge(b));
      counts.push_back(c[static_cast<std::size_t>(b)]);
    }
    edges.push_back(LatencyHistogram::upper_edge(hi));
    PlotOptions o;
    o.title = "bench dds " + r.phase + "/" + r.variant.name + ": source stamp -> detection (" +
              std::to_string(r.hist.count()) + " frames)";
    o.y_label = "frames";
    o.budget_ms = budget_ms;
    const std::string base = dir + "/dds-" + r.phase + "-" + r.variant.name;
    if (auto e = plot_histogram_buckets(base + "-histogram.png", edges, counts, o); !e) return e;
    timelines[r.phase].push_back({r.variant.name, r.lat_ms, r.t_s});
  }
  for (const auto& [phase, series] : timelines) {
    PlotOptions o;
    o.title = "bench dds " + phase + ": latency over time";
    o.x_label = "time since the run's start (s)";
    o.y_label = "latency (ms)";
    o.budget_ms = budget_ms;
    if (auto e = plot_timeline(dir + "/dds-" + phase + "-timeline.png", series, o); !e) return e;
  }
  return {};
}

}  // namespace

int bench_dds_main(int argc, char** argv) {
  CLI::App app{"anomnovic bench dds: end to end over loopback DDS with a separate play process"};
  Args a;
  app.add_option("--config", a.config, "component YAML config (docs/component.md)");
  app.add_option("--model", a.model,
                 "MAE model directory instead of --config (default: the shipped "
                 "models/workspace-mae-s)");
  app.add_option("--images", a.images,
                 "folder of frames to publish (default: synthesized frames of --size)");
  app.add_option("--size", a.size, "synthesized frame size WxH");
  app.add_option("--rate", a.rate, "nominal rate, frames per second");
  app.add_option("--duration", a.duration_s, "seconds per phase and variant");
  app.add_option("--calibration", a.calibration_s,
                 "seconds of the calibration run (sustainable rate = 1000 / processing p50)");
  app.add_option("--max-rate", a.max_rate, "cap of the overload rate, frames per second");
  app.add_option("--threads", a.threads, "MAE workers with --model (with --config: its own)");
  app.add_option("--cpus", a.cpus,
                 "CPUs of the pinned variants, one per thread (default: the last ones allowed)");
  app.add_option("--fifo-priority", a.fifo_priority, "SCHED_FIFO priority of the fifo variants");
  app.add_option("--phases", a.phases, "nominal, overload (comma-separated)");
  app.add_option("--variants", a.variants, "plain, pinned, fifo, pinned+fifo (comma-separated)");
  app.add_option("--budget-ms", a.budget_ms,
                 "latency budget (default: the config's health.latency_budget_ms)");
  app.add_flag("--fail-over-budget", a.fail_over_budget,
               "exit 3 when a nominal-phase p99 exceeds the budget");
  app.add_option("--json", a.json, "write the results and machine facts as JSON");
  app.add_option("--plots", a.plots, "write PNG plots (histograms, latency over time) here");
  app.add_option("--domain", a.domain, "DDS domain id (default: 150 + pid % 80)");
  app.add_option("--baseline", a.baseline,
                 "after the DDS runs, the same frames in-process: ours vs libtorch, or none")
      ->check(CLI::IsMember({"libtorch", "none"}));
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  auto usage = [](const std::string& m) {
    std::fprintf(stderr, "%s: %s\n", kTag, m.c_str());
    return 2;
  };
  if (a.baseline == "libtorch") {  // passive OpenMP waits, as bench pipeline (torch_baseline.hpp)
    int threads = a.threads;
    if (!a.config.empty()) {
      auto nc = component::load_node_config(a.config);
      if (nc) threads = nc->pipeline.threads;
    }
    reexec_with_torch_env("dds", std::max(threads, 1), argc, argv);
  }
  if (!(a.rate > 0.0) || !(a.duration_s > 0.0) || !(a.calibration_s > 0.0) || !(a.max_rate > 0.0)) {
    return usage("--rate, --duration, --calibration and --max-rate must be > 0");
  }
  std::vector<std::string> phases = split(a.phases);
  for (const auto& p : phases) {
    if (p != "nominal" && p != "overload") {
      return usage("--phases: expected nominal and/or overload, got '" + p + "'");
    }
  }
  std::vector<Variant> variants;
  for (const auto& v : split(a.variants)) {
    if (v == "plain") {
      variants.push_back({v, false, false});
    } else if (v == "pinned") {
      variants.push_back({v, true, false});
    } else if (v == "fifo") {
      variants.push_back({v, false, true});
    } else if (v == "pinned+fifo") {
      variants.push_back({v, true, true});
    } else {
      return usage("--variants: expected plain, pinned, fifo or pinned+fifo, got '" + v + "'");
    }
  }
  if (phases.empty() || variants.empty()) return usage("--phases and --variants: none given");
  if (!a.config.empty() && !a.model.empty()) return usage("--config and --model are exclusive");

  Bench b;
  b.a = a;
  NodeConfig& cfg = b.base;
  if (!a.config.empty()) {
    auto c = component::load_node_config(a.config);
    if (!c) return usage(c.error().message);
    cfg = *c;
  } else {
    std::string model = a.model.empty() ? default_model() : a.model;
    if (model.empty()) {
      return usage(
          "no model: the shipped models/workspace-mae-s was not found (working directory, "
          "beside the build tree); pass --model DIR or --config FILE");
    }
    auto lc = component::model_localize_config(model);
    if (!lc) return usage("--model " + model + ": " + lc.error().message);
    cfg.pipeline.model_dir = model;
    cfg.pipeline.localize = *lc;
    if (a.threads < 1) return usage("--threads: expected >= 1");
    cfg.pipeline.threads = a.threads;
    cfg.pipeline.cpus.clear();
  }
  if (!a.cpus.empty()) {
    std::vector<int> cpus;
    if (!runtime::parse_cpu_list(a.cpus, &cpus) ||
        static_cast<int>(cpus.size()) != cfg.pipeline.threads) {
      return usage("--cpus: expected one CPU per thread (" + std::to_string(cfg.pipeline.threads) +
                   "), got '" + a.cpus + "'");
    }
  }
  const double budget = a.budget_ms >= 0.0 ? a.budget_ms : cfg.latency_budget_ms;
  cfg.latency_budget_ms = budget;
  if (a.fail_over_budget) {
    if (!(budget > 0.0)) {
      return usage(
          "--fail-over-budget: no budget (health.latency_budget_ms in --config, or --budget-ms)");
    }
    if (std::find(phases.begin(), phases.end(), "nominal") == phases.end()) {
      return usage("--fail-over-budget: needs the nominal phase");
    }
  }
  // A private domain and pid-suffixed topics on UDP loopback.
  const std::string sfx = std::to_string(getpid());
  cfg.domain_id = a.domain >= 0 ? a.domain : 150 + static_cast<int>(getpid() % 80);
  cfg.participant_profile = std::string(qos::kParticipantLoopback);
  cfg.image_topic = "/anomnovic_bench_" + sfx + "/image_raw";
  cfg.detections_topic = "/anomnovic_bench_" + sfx + "/detections";
  cfg.anomaly_topic = "/anomnovic_bench_" + sfx + "/anomaly_detections";
  cfg.diagnostics_topic = "/anomnovic_bench_" + sfx + "/diagnostics";

  b.tmp_dir = (fs::temp_directory_path() / ("anomnovic-bench-dds-" + sfx)).string();
  std::error_code ec;
  fs::create_directories(b.tmp_dir, ec);
  // Frames: the given folder, or synthesized (noise with a red block, per-frame seed).
  int max_w = 1, max_h = 1;
  if (!a.images.empty()) {
    b.images_dir = a.images;
    int readable = 0;
    for (const auto& e : fs::directory_iterator(a.images, ec)) {
      if (!e.is_regular_file() || e.path().filename().string()[0] == '.') continue;
      auto img = component::read_rgb(e.path().string());
      if (!img) continue;
      ++readable;
      max_w = std::max(max_w, img->width);
      max_h = std::max(max_h, img->height);
    }
    if (ec || readable == 0) return usage("--images " + a.images + ": no readable images");
  } else {
    int w = 0, h = 0;
    if (std::sscanf(a.size.c_str(), "%dx%d", &w, &h) != 2 || w < 1 || h < 1 || w > 8192 ||
        h > 8192) {
      return usage("--size: expected WxH (1-8192), got '" + a.size + "'");
    }
    b.images_dir = b.tmp_dir + "/frames";
    fs::create_directories(b.images_dir, ec);
    for (int i = 0; i < a.synth_frames; ++i) {
      std::vector<std::uint8_t> rgb = testing::blob_frame_rgb(w, h, static_cast<unsigned>(i + 1));
      cv::Mat m(h, w, CV_8UC3, rgb.data());
      cv::Mat bgr;
      cv::cvtColor(m, bgr, cv::COLOR_RGB2BGR);
      char name[32];
      std::snprintf(name, sizeof(name), "/frame%03d.png", i);
      if (!cv::imwrite(b.images_dir + name, bgr)) {
        std::fprintf(stderr, "%s: cannot write %s%s\n", kTag, b.images_dir.c_str(), name);
        return 1;
      }
    }
    max_w = w;
    max_h = h;
  }
  cfg.pipeline.max_frame_width = std::max(cfg.pipeline.max_frame_width, max_w);
  cfg.pipeline.max_frame_height = std::max(cfg.pipeline.max_frame_height, max_h);

  // The bench's own participant: the detections reader. Intraprocess delivery off, so the
  // node's detections reach it over UDP loopback like another process's.
  const std::string profiles = cfg.qos_profiles_file.empty()
                                   ? std::string(component::default_qos_profiles_file())
                                   : cfg.qos_profiles_file;
  if (std::string e = qos::load_profiles(profiles); !e.empty()) {
    std::fprintf(stderr, "%s: %s\n", kTag, e.c_str());
    return 1;
  }
  eprosima::fastrtps::LibrarySettingsAttributes lib;
  lib.intraprocess_delivery = eprosima::fastrtps::INTRAPROCESS_OFF;
  eprosima::fastrtps::xmlparser::XMLProfileManager::library_settings(lib);
  b.participant = dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
      cfg.domain_id, std::string(qos::kParticipantLoopback));
  if (b.participant == nullptr) {
    std::fprintf(stderr, "%s: DDS: cannot create a participant on domain %d\n", kTag,
                 cfg.domain_id);
    return 1;
  }
  b.subscriber = b.participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
  dds::TypeSupport det_type(new vision_msgs::msg::Detection2DArrayPubSubType());
  det_type.register_type(b.participant);
  b.det_topic = b.participant->create_topic(idl::ros_topic_to_dds(cfg.detections_topic).name,
                                            det_type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  if (b.subscriber == nullptr || b.det_topic == nullptr) {
    std::fprintf(stderr, "%s: DDS: cannot create the detections subscriber\n", kTag);
    return 1;
  }
  std::fprintf(stderr,
               "%s: model %s, %d thread(s), frames %s (%dx%d max), domain %d (loopback), "
               "budget %s\n",
               kTag, cfg.pipeline.model_dir.c_str(), cfg.pipeline.threads, b.images_dir.c_str(),
               max_w, max_h, cfg.domain_id,
               budget > 0 ? (std::to_string(budget) + " ms").c_str() : "off");

  // Calibration (only for the overload phase): the processing p50 at the nominal rate, no
  // pinning.
  const bool calibrate = std::find(phases.begin(), phases.end(), "overload") != phases.end();
  RunResult cal;
  double sustainable = 0.0, overload = 0.0;
  if (calibrate) {
    std::fprintf(stderr, "%s: calibration, %.1f s at %g Hz\n", kTag, a.calibration_s, a.rate);
    cal = b.run("calibration", {"plain", false, false}, a.rate, a.calibration_s);
    if (!cal.error.empty() || cal.processing.n == 0 || !(cal.processing.p50 > 0.0)) {
      std::fprintf(stderr, "%s: calibration failed: %s\n", kTag,
                   cal.error.empty() ? "no frame processed" : cal.error.c_str());
      return 1;
    }
    sustainable = 1000.0 / cal.processing.p50;
    overload = std::min(2.0 * sustainable, a.max_rate);
    std::fprintf(stderr, "%s: processing p50 %.3f ms -> sustainable %.2f Hz, overload %.2f Hz%s\n",
                 kTag, cal.processing.p50, sustainable, overload,
                 overload < 2.0 * sustainable ? " (capped by --max-rate)" : "");
  }

  std::vector<RunResult> runs;
  bool failed = false;
  for (const auto& phase : phases) {
    for (const auto& v : variants) {
      const double rate = phase == "nominal" ? a.rate : overload;
      std::fprintf(stderr, "%s: %s/%s, %.1f s at %.2f Hz\n", kTag, phase.c_str(), v.name.c_str(),
                   a.duration_s, rate);
      runs.push_back(b.run(phase, v, rate, a.duration_s));
      if (!runs.back().error.empty()) failed = true;
    }
  }
  print_table(runs);

  // Baseline: the same frames in-process, ours (Pipeline::process) vs bench pipeline's libtorch
  // baseline, alternating blocks.
  nlohmann::json jb = {{"engine", a.baseline}, {"available", false}};
  if (a.baseline == "libtorch") {
    std::vector<fs::path> files;
    for (const auto& e : fs::directory_iterator(b.images_dir, ec)) {
      if (e.is_regular_file() && e.path().filename().string()[0] != '.') files.push_back(e.path());
    }
    std::sort(files.begin(), files.end());
    std::vector<component::RgbImage> frames;
    for (const fs::path& f : files) {
      if (frames.size() >= 32) break;
      auto img = component::read_rgb(f.string());
      if (img) frames.push_back(std::move(*img));
    }
    std::fprintf(stderr, "%s: baseline, %d frames in-process, ours vs libtorch\n", kTag,
                 kBaselineFrames);
    auto c =
        compare_processing(cfg.pipeline, frames, kBaselineFrames, kBaselineWarmup, kBaselineBlock);
    if (!c) {
      std::fprintf(stderr, "%s: baseline: %s\n", kTag, c.error().message.c_str());
      jb["reason"] = c.error().message;
      failed = true;
    } else {
      jb["frames"] = c->frames;
      jb["ours_processing_ms"] = summary_json(c->ours);
      if (c->available) {
        jb["available"] = true;
        jb["libtorch_processing_ms"] = summary_json(c->libtorch);
        jb["ratio_libtorch_over_ours_p50"] = c->libtorch.p50 / c->ours.p50;
        jb["method"] =
            "in-process after the DDS runs, same frames: Pipeline::process vs bench pipeline's "
            "libtorch baseline, blocks of " +
            std::to_string(kBaselineBlock) + " frames alternating";
        std::printf(
            "processing p50 ours / libtorch / ratio: %.3f / %.3f ms / %.2fx (%d frames "
            "in-process, bench pipeline's baseline)\n",
            c->ours.p50, c->libtorch.p50, c->libtorch.p50 / c->ours.p50, c->frames);
      } else {
        jb["reason"] = c->note;
        std::printf("processing p50 ours / libtorch / ratio: %.3f / - / - (libtorch: %s)\n",
                    c->ours.p50, c->note.c_str());
      }
    }
  }

  bool over = false;
  double worst_nominal_p99 = 0.0;
  for (const RunResult& r : runs) {
    if (r.phase != "nominal") continue;
    worst_nominal_p99 = std::max(worst_nominal_p99, r.hist.percentile(0.99));
  }
  if (budget > 0.0) {
    over = worst_nominal_p99 > budget;
    std::printf("budget %.3f ms: nominal-phase p99 (worst variant) %.3f ms: %s\n", budget,
                worst_nominal_p99, over ? "OVER BUDGET" : "within");
  }

  if (!a.json.empty()) {
    const std::string isa =
        cfg.pipeline.isa.empty() ? kernels::to_string(kernels::best_isa()) : cfg.pipeline.isa;
    nlohmann::json j = report_json("dds", isa, {current_thread_placement("bench main")});
    j["config"] = {{"model", cfg.pipeline.model_dir},
                   {"config_file", a.config},
                   {"threads", cfg.pipeline.threads},
                   {"frames", b.images_dir == a.images ? a.images : "synthesized " + a.size},
                   {"max_frame", {max_w, max_h}},
                   {"nominal_rate_hz", a.rate},
                   {"duration_s", a.duration_s},
                   {"domain_id", cfg.domain_id},
                   {"participant_profile", cfg.participant_profile},
                   {"latency",
                    "detection receipt (bench reader) - image header.stamp (set by "
                    "anomnovic play at publish), system clock, one host"}};
    if (calibrate) {
      j["calibration"] = {{"duration_s", a.calibration_s},
                          {"processing_ms", summary_json(cal.processing)},
                          {"sustainable_rate_hz", sustainable},
                          {"overload_rate_hz", overload},
                          {"overload_capped", overload < 2.0 * sustainable}};
    } else {
      j["calibration"] = nullptr;  // no overload phase
    }
    j["histogram"] = {{"buckets", LatencyHistogram::kBuckets},
                      {"min_edge_ms", LatencyHistogram::kMinMs},
                      {"per_decade", LatencyHistogram::kPerDecade},
                      {"decades", LatencyHistogram::kDecades},
                      {"percentile",
                       "upper edge of the nearest-rank sample's bucket, capped at "
                       "the exact max (at most 2.33 % high)"}};
    nlohmann::json jr = nlohmann::json::array();
    for (const RunResult& r : runs) jr.push_back(run_json(r));
    j["runs"] = std::move(jr);
    j["baseline"] = jb;
    j["budget"] = {{"latency_budget_ms", budget},
                   {"nominal_p99_ms", worst_nominal_p99},
                   {"over_budget", over}};
    const fs::path parent = fs::path(a.json).parent_path();
    if (!parent.empty()) fs::create_directories(parent, ec);
    if (auto e = write_json(a.json, j); !e) {
      std::fprintf(stderr, "%s: %s\n", kTag, e.error().message.c_str());
      failed = true;
    }
  }
  if (!a.plots.empty()) {
    if (auto e = write_plots(a.plots, runs, budget); !e) {
      std::fprintf(stderr, "%s: plots: %s\n", kTag, e.error().message.c_str());
      failed = true;
    }
  }
  if (failed) return 1;
  if (a.fail_over_budget && over) return 3;
  return 0;
}

}  // namespace anomnovic::bench
