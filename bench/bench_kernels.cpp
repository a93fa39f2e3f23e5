// bench_kernels.cpp: see bench_kernels.hpp.
#include "bench_kernels.hpp"

#include <cblas.h>
#include <pthread.h>
#include <sched.h>

#include <CLI/CLI.hpp>
#include <Eigen/Core>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <functional>
#include <memory>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/kernels/kernels.hpp"
#include "machine.hpp"
#include "peak.hpp"
#include "stats.hpp"

extern "C" {
char* openblas_get_corename(void);
char* openblas_get_config(void);
void openblas_set_num_threads(int);
}

namespace anomnovic::bench {
namespace {

using Clock = std::chrono::steady_clock;
using kernels::Isa;
using kernels::KernelTable;

struct Shape {
  const char* name;
  int m, k, n;
};

// The MAE's GEMMs (perf.md §1.4): encoder width 768 / MLP 3072, decoder 512 / 2048, head 1280.
constexpr Shape kShapes[] = {
    {"enc_qkv", 197, 768, 2304},    {"enc_proj", 197, 768, 768},    {"enc_fc1", 197, 768, 3072},
    {"enc_fc2", 197, 3072, 768},    {"enc_qkv_b2", 394, 768, 2304}, {"enc_fc1_b2", 394, 768, 3072},
    {"enc_fc2_b2", 394, 3072, 768}, {"dec_qkv", 197, 512, 1536},    {"dec_proj", 197, 512, 512},
    {"dec_fc1", 197, 512, 2048},    {"dec_fc2", 197, 2048, 512},    {"pred", 197, 512, 1280},
};

struct AlignedFree {
  void operator()(float* p) const { std::free(p); }
};
using AlignedFloats = std::unique_ptr<float, AlignedFree>;
AlignedFloats aligned_floats(std::size_t n) {
  return AlignedFloats(static_cast<float*>(std::aligned_alloc(64, (n * 4 + 63) / 64 * 64)));
}

void pin_to_cpu(int cpu) {
  cpu_set_t set;
  CPU_ZERO(&set);
  CPU_SET(cpu, &set);
  pthread_setaffinity_np(pthread_self(), sizeof(set), &set);
}

// Runs job(worker) on `threads` workers: the caller is worker 0, one pinned helper thread
// (spin-waiting between jobs) is worker 1. Tiny on purpose: the real pool lives in runtime/.
class LocalPool {
 public:
  explicit LocalPool(int threads) : threads_(threads) {
    pin_to_cpu(0);
    if (threads_ > 1) {
      helper_ = std::thread([this] {
        pin_to_cpu(1);
        int seen = 0;
        for (;;) {
          int g;
          while ((g = generation_.load(std::memory_order_acquire)) == seen) {
          }
          seen = g;
          if (stop_.load()) return;
          (*job_)(1);
          done_.fetch_add(1, std::memory_order_acq_rel);
        }
      });
    }
  }
  ~LocalPool() {
    if (helper_.joinable()) {
      stop_.store(true);
      generation_.fetch_add(1, std::memory_order_acq_rel);
      helper_.join();
    }
  }
  void run(const std::function<void(int)>& job) {
    job_ = &job;
    if (threads_ > 1) {
      done_.store(0, std::memory_order_relaxed);
      generation_.fetch_add(1, std::memory_order_acq_rel);
    }
    job(0);
    if (threads_ > 1) {
      while (done_.load(std::memory_order_acquire) < threads_ - 1) {
      }
    }
  }

 private:
  int threads_;
  std::thread helper_;
  const std::function<void(int)>* job_ = nullptr;
  std::atomic<int> generation_{0};
  std::atomic<int> done_{0};
  std::atomic<bool> stop_{false};
};

struct Options {
  std::string isa = "simd";
  int threads = 1;
  int reps = 21;
  std::string shapes;
  std::string libs = "ours,openblas,eigen";
  std::string json;
  std::string stat = "p50";
  bool list_shapes = false;
};

std::vector<std::string> split(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

bool contains(const std::vector<std::string>& v, const std::string& x) {
  return std::find(v.begin(), v.end(), x) != v.end();
}

// seconds per run: 3 warm-up runs, then `reps` timed runs
Summary time_runs(int reps, const std::function<void()>& fn) {
  for (int i = 0; i < 3; ++i) fn();
  std::vector<double> secs;
  secs.reserve(reps);
  for (int i = 0; i < reps; ++i) {
    const auto t0 = Clock::now();
    fn();
    secs.push_back(std::chrono::duration<double>(Clock::now() - t0).count());
  }
  return summarize(std::move(secs));
}

double max_rel_diff(const float* x, const float* y, std::size_t n) {
  double diff = 0.0, scale = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    diff = std::max(diff, static_cast<double>(std::fabs(x[i] - y[i])));
    scale = std::max(scale, static_cast<double>(std::fabs(y[i])));
  }
  return scale > 0.0 ? diff / scale : diff;
}

nlohmann::json summary_seconds_json(const Summary& s) {
  return {{"min_s", s.min}, {"p50_s", s.p50},   {"p90_s", s.p90}, {"p99_s", s.p99},
          {"max_s", s.max}, {"mean_s", s.mean}, {"n", s.n}};
}

}  // namespace
}  // namespace anomnovic::bench

int bench_kernels_main(int argc, char** argv) {
  using namespace anomnovic::bench;
  namespace k = anomnovic::kernels;
  Options o;
  CLI::App app{"f32 GEMM at the MAE's shapes: ours (per ISA) vs OpenBLAS vs Eigen vs FMA peak",
               "kernels"};
  app.add_option("--isa", o.isa, "comma list of scalar,avx2,avx512, or 'simd' / 'all'");
  app.add_option("--threads", o.threads, "threads for ours and OpenBLAS (Eigen runs 1)")
      ->check(CLI::Range(1, 2));
  app.add_option("--reps", o.reps, "timed runs per measurement (after 3 warm-up runs)")
      ->check(CLI::Range(1, 100000));
  app.add_option("--shapes", o.shapes, "comma list of shape names (default: all)");
  app.add_option("--libs", o.libs, "comma list of ours,openblas,eigen");
  app.add_option("--json", o.json, "write the results as JSON to this file");
  app.add_option("--stat", o.stat,
                 "which run gives the table's GFLOP/s: p50 (median) or best (fastest run; "
                 "useful on a loaded machine)")
      ->check(CLI::IsMember({"p50", "best"}));
  app.add_flag("--list-shapes", o.list_shapes, "print the shape names and exit");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  if (o.list_shapes) {
    for (const Shape& s : kShapes) std::printf("%-12s M=%d K=%d N=%d\n", s.name, s.m, s.k, s.n);
    return 0;
  }

  std::vector<k::Isa> isas;
  if (o.isa == "simd" || o.isa == "all") {
    for (k::Isa isa : k::kAllIsas) {
      if (k::isa_supported(isa) && (o.isa == "all" || isa != k::Isa::kScalar)) isas.push_back(isa);
    }
  } else {
    for (const std::string& name : split(o.isa)) {
      k::Isa isa;
      if (!k::parse_isa(name, &isa)) {
        std::fprintf(stderr, "--isa: unknown ISA '%s' (expected scalar, avx2, avx512)\n",
                     name.c_str());
        return 2;
      }
      if (!k::isa_supported(isa)) {
        std::fprintf(stderr, "--isa: this CPU lacks %s\n", name.c_str());
        return 2;
      }
      isas.push_back(isa);
    }
  }
  std::vector<Shape> shapes;
  const std::vector<std::string> wanted = split(o.shapes);
  for (const Shape& s : kShapes) {
    if (wanted.empty() || contains(wanted, s.name)) shapes.push_back(s);
  }
  if (shapes.empty()) {
    std::fprintf(stderr, "--shapes: no known shape in '%s' (see --list-shapes)\n",
                 o.shapes.c_str());
    return 2;
  }
  const std::vector<std::string> libs = split(o.libs);
  for (const std::string& l : libs) {
    if (l != "ours" && l != "openblas" && l != "eigen") {
      std::fprintf(stderr, "--libs: unknown library '%s' (expected ours, openblas, eigen)\n",
                   l.c_str());
      return 2;
    }
  }
  const bool run_ours = contains(libs, "ours");
  const bool run_blas = contains(libs, "openblas");
  const bool run_eigen = contains(libs, "eigen");

  openblas_set_num_threads(o.threads);
  const char* coretype = std::getenv("OPENBLAS_CORETYPE");
  const char* l2size = std::getenv("OPENBLAS_L2_SIZE");
  std::printf("threads=%d  reps=%d  OpenBLAS core=%s (%s)  Eigen %d.%d.%d (1 thread, %s)\n",
              o.threads, o.reps, openblas_get_corename(), openblas_get_config(),
              EIGEN_WORLD_VERSION, EIGEN_MAJOR_VERSION, EIGEN_MINOR_VERSION,
              Eigen::SimdInstructionSetsInUse());
  if (coretype != nullptr || l2size != nullptr) {
    std::printf(
        "note: OPENBLAS_CORETYPE=%s OPENBLAS_L2_SIZE=%s are set: they force OpenBLAS's "
        "kernels; unset them for the AVX-512 baseline\n",
        coretype ? coretype : "(unset)", l2size ? l2size : "(unset)");
  }
  // Measured again at the end; the higher median of the two is the peak (foreign load only
  // ever lowers it).
  double peak = measure_fma_peak_gflops(o.threads, 0.5);
  std::printf("measured FP32 FMA peak (%s, %d thread%s, median): %.1f GFLOP/s\n",
              fma_peak_uses_avx512() ? "zmm" : "ymm", o.threads, o.threads > 1 ? "s" : "", peak);

  std::string header = "shape          M     K     N";
  if (run_ours) {
    for (k::Isa isa : isas) {
      char col[64];
      std::snprintf(col, sizeof col, " | %8s GF/s  %%pk", k::to_string(isa));
      header += col;
    }
  }
  if (run_blas) header += " | openblas GF/s  %pk";
  if (run_eigen) header += " |  eigen1T GF/s  %pk";
  std::printf("%s   (GF/s from the %s run)\n", header.c_str(),
              o.stat == "p50" ? "median" : "fastest");
  const bool best = o.stat == "best";

  nlohmann::json results = nlohmann::json::array();
  std::mt19937_64 rng(12345);
  std::uniform_real_distribution<float> dist(-1.0f, 1.0f);
  LocalPool pool(o.threads);
  double worst_diff = 0.0;
  for (const Shape& s : shapes) {
    const std::size_t a_n = static_cast<std::size_t>(s.m) * s.k;
    const std::size_t w_n = static_cast<std::size_t>(s.n) * s.k;
    const std::size_t c_n = static_cast<std::size_t>(s.m) * s.n;
    const double flop = 2.0 * s.m * s.n * s.k;
    AlignedFloats a = aligned_floats(a_n), w = aligned_floats(w_n);
    AlignedFloats c_ours = aligned_floats(c_n), c_blas = aligned_floats(c_n);
    for (std::size_t i = 0; i < a_n; ++i) a.get()[i] = dist(rng);
    for (std::size_t i = 0; i < w_n; ++i) w.get()[i] = dist(rng);
    std::printf("%-12s %5d %5d %5d", s.name, s.m, s.k, s.n);
    std::fflush(stdout);
    nlohmann::json row = {{"shape", s.name}, {"m", s.m}, {"k", s.k}, {"n", s.n}, {"flop", flop}};

    // reference output for the sanity check: OpenBLAS
    cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, s.m, s.n, s.k, 1.0f, a.get(), s.k, w.get(),
                s.k, 0.0f, c_blas.get(), s.n);
    if (run_ours) {
      for (k::Isa isa : isas) {
        const KernelTable& t = k::kernel_table(isa);
        AlignedFloats packed = aligned_floats(t.gemm_packed_floats(s.n, s.k));
        t.gemm_pack_nt(w.get(), s.n, s.k, s.k, packed.get());
        const std::size_t scratch_n = t.gemm_scratch_floats(t.gemm_tile_m, s.k);
        std::vector<AlignedFloats> scratch;
        for (int i = 0; i < o.threads; ++i) scratch.push_back(aligned_floats(scratch_n));
        struct TileBounds {
          int m0, m1, n0, n1;
        };
        std::vector<TileBounds> tiles;
        for (int m0 = 0; m0 < s.m; m0 += t.gemm_tile_m)
          for (int n0 = 0; n0 < s.n; n0 += t.gemm_tile_n)
            tiles.push_back(
                {m0, std::min(s.m, m0 + t.gemm_tile_m), n0, std::min(s.n, n0 + t.gemm_tile_n)});
        k::GemmParams p;
        p.m = s.m;
        p.n = s.n;
        p.k = s.k;
        p.a = a.get();
        p.lda = s.k;
        p.packed_b = packed.get();
        p.c = c_ours.get();
        p.ldc = s.n;
        std::atomic<int> next{0};
        const std::function<void(int)> job = [&](int worker) {
          for (int i; (i = next.fetch_add(1, std::memory_order_relaxed)) <
                      static_cast<int>(tiles.size());) {
            const TileBounds& tb = tiles[i];
            t.gemm(p, tb.m0, tb.m1, tb.n0, tb.n1, scratch[worker].get());
          }
        };
        const Summary sum = time_runs(o.reps, [&] {
          next.store(0, std::memory_order_relaxed);
          pool.run(job);
        });
        const double diff = max_rel_diff(c_ours.get(), c_blas.get(), c_n);
        worst_diff = std::max(worst_diff, diff);
        const double gf = flop / (best ? sum.min : sum.p50) / 1e9;
        std::printf(" | %13.1f %4.0f", gf, 100.0 * gf / peak);
        std::fflush(stdout);
        row[std::string("ours_") + k::to_string(isa)] = {
            {"gflops_p50", flop / sum.p50 / 1e9},
            {"gflops_best", flop / sum.min / 1e9},
            {"peak_fraction_p50", flop / sum.p50 / 1e9 / peak},
            {"tiles", tiles.size()},
            {"tile_m", t.gemm_tile_m},
            {"tile_n", t.gemm_tile_n},
            {"max_rel_diff_vs_openblas", diff},
            {"time", summary_seconds_json(sum)}};
      }
    }
    if (run_blas) {
      const Summary sum = time_runs(o.reps, [&] {
        cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, s.m, s.n, s.k, 1.0f, a.get(), s.k,
                    w.get(), s.k, 0.0f, c_blas.get(), s.n);
      });
      const double gf = flop / (best ? sum.min : sum.p50) / 1e9;
      std::printf(" | %13.1f %4.0f", gf, 100.0 * gf / peak);
      std::fflush(stdout);
      row["openblas"] = {{"gflops_p50", flop / sum.p50 / 1e9},
                         {"gflops_best", flop / sum.min / 1e9},
                         {"peak_fraction_p50", flop / sum.p50 / 1e9 / peak},
                         {"time", summary_seconds_json(sum)}};
    }
    if (run_eigen) {
      using RowMajor = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
      Eigen::Map<const RowMajor> am(a.get(), s.m, s.k);
      Eigen::Map<const RowMajor> wm(w.get(), s.n, s.k);
      Eigen::Map<RowMajor> cm(c_ours.get(), s.m, s.n);
      const Summary sum = time_runs(o.reps, [&] { cm.noalias() = am * wm.transpose(); });
      const double gf = flop / (best ? sum.min : sum.p50) / 1e9;
      // Eigen is single-threaded here: its % is against the 1-thread peak share.
      const double peak1 = peak / o.threads;
      std::printf(" | %13.1f %4.0f", gf, 100.0 * gf / peak1);
      row["eigen"] = {{"gflops_p50", flop / sum.p50 / 1e9},
                      {"gflops_best", flop / sum.min / 1e9},
                      {"threads", 1},
                      {"peak_fraction_1thread_p50", flop / sum.p50 / 1e9 / peak1},
                      {"time", summary_seconds_json(sum)}};
    }
    std::printf("\n");
    results.push_back(row);
  }
  const double peak_end = measure_fma_peak_gflops(o.threads, 0.5);
  std::printf("FMA peak at the end: %.1f GFLOP/s (the %% columns use the start value %.1f)\n",
              peak_end, peak);
  if (run_ours) {
    std::printf("max |ours - openblas| / max |openblas| over all shapes: %.2e\n", worst_diff);
  }

  if (!o.json.empty()) {
    nlohmann::json j;
    j["benchmark"] = "kernels";
    std::string isa_names;
    for (k::Isa isa : isas)
      isa_names += std::string(isa_names.empty() ? "" : ",") + k::to_string(isa);
    j["machine"] = machine_facts(isa_names);
    j["cpu_model"] = cpu_model();
    j["threads"] = o.threads;
    j["reps"] = o.reps;
    j["fma_peak_gflops"] = peak;
    j["fma_peak_gflops_end"] = peak_end;
    j["table_stat"] = o.stat;
    j["fma_peak_isa"] = fma_peak_uses_avx512() ? "avx512" : "avx2";
    j["openblas_core"] = openblas_get_corename();
    j["openblas_config"] = openblas_get_config();
    j["openblas_coretype_env"] = coretype ? coretype : "";
    j["eigen_version"] = std::to_string(EIGEN_WORLD_VERSION) + "." +
                         std::to_string(EIGEN_MAJOR_VERSION) + "." +
                         std::to_string(EIGEN_MINOR_VERSION);
    j["eigen_threads"] = 1;
    j["shapes"] = results;
    std::ofstream out(o.json);
    if (!out) {
      std::fprintf(stderr, "--json: cannot write '%s'\n", o.json.c_str());
      return 1;
    }
    out << j.dump(2) << "\n";
    std::printf("wrote %s\n", o.json.c_str());
  }
  return 0;
}
