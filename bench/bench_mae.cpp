// bench_mae.cpp: MAE forward latency, ours next to libtorch, same weights, same threads.
//
// Method: build both once; warm up; then alternate blocks of `block` runs (ours, then
// libtorch, then ONNX Runtime when --ort-lib/--ort-model are given) until each has `runs`
// samples, so all see the same foreign load over the same minutes. Report min/p50/p90/p99/max,
// GFLOP/s, the fraction of the FMA peak measured at the start of the same run, the ratio
// baseline/ours at p50, the output agreement, and a per-node-kind breakdown.
#include "bench_mae.hpp"

#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/runtime/mae.hpp"
#include "machine.hpp"
#include "ort_baseline.hpp"
#include "peak.hpp"
#include "random_mae.hpp"
#include "stats.hpp"
#include "torch_baseline.hpp"

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include <torch/torch.h>
#endif

namespace anomnovic::bench {
namespace {

using Clock = std::chrono::steady_clock;

struct Args {
  std::string model;
  std::string isa;
  int threads = 1;
  std::string cpus;
  std::string placement = "dynamic";
  int runs = 50;
  int warmup = 3;
  int block = 5;
  int batch = 1;
  std::string baseline = "libtorch";
  std::string json;
  bool no_reexec = false;
  std::string ort_lib;    // libonnxruntime.so.1: adds ONNX Runtime as an engine
  std::string ort_model;  // the same model as ONNX (tools/export_mae_onnx.py)
  bool ort_spin = true;
  std::string write_model;  // write the random paper-configuration model here and exit
};

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

nlohmann::json summary_json(const Summary& s) {
  return {{"min_ms", s.min}, {"p50_ms", s.p50},   {"p90_ms", s.p90}, {"p99_ms", s.p99},
          {"max_ms", s.max}, {"mean_ms", s.mean}, {"n", s.n}};
}

// Node names look like "blocks.3.attn.qkv": group by the last part's kind.
std::string node_kind(const std::string& name) {
  if (name.find(".pack_a") != std::string::npos) return "gemm A packing";
  if (name.find("attn.qkv") != std::string::npos) return "gemm qkv";
  if (name.find("attn.proj") != std::string::npos) return "gemm proj";
  if (name.find("mlp.fc1") != std::string::npos) return "gemm fc1+gelu";
  if (name.find("mlp.fc2") != std::string::npos) return "gemm fc2";
  if (name.size() >= 5 && name.compare(name.size() - 5, 5, ".attn") == 0) return "attention";
  if (name.find("norm") != std::string::npos) return "layer norm";
  return name;  // patchify, patch_embed, decoder_embed, decoder_pred, ...
}

int run(const Args& a) {
  // Runtime set-up (pool, ISA, placement).
  kernels::Isa isa = kernels::Isa::kScalar;
  const char* isa_error = nullptr;
  if (!kernels::resolve_isa(a.isa, &isa, &isa_error)) {
    std::fprintf(stderr, "anomnovic bench mae: --isa: %s\n", isa_error);
    return 2;
  }
  runtime::Placement placement = runtime::Placement::kDynamic;
  runtime::parse_placement(a.placement, &placement);
  runtime::WorkerPoolConfig pc;
  pc.threads = a.threads;
  if (!a.cpus.empty()) {
    if (!runtime::parse_cpu_list(a.cpus, &pc.cpus)) {
      std::fprintf(stderr, "anomnovic bench mae: --cpus: cannot parse '%s'\n", a.cpus.c_str());
      return 2;
    }
    pc.pin_caller = true;
  }
  auto pool = runtime::WorkerPool::create(pc);
  if (!pool) {
    std::fprintf(stderr, "anomnovic bench mae: %s\n", pool.error().message.c_str());
    return 2;
  }

  // Weights: the given model directory, or the paper configuration with seeded random
  // weights written to a temporary directory.
  std::string dir = a.model;
  std::string temp;
  runtime::MaeConfig cfg;
  if (!a.write_model.empty()) {
    if (auto r = testing::write_random_mae(cfg, a.write_model, 20261213); !r) {
      std::fprintf(stderr, "anomnovic bench mae: %s\n", r.error().message.c_str());
      return 1;
    }
    std::printf("wrote the paper-configuration MAE with the bench's random weights to %s\n",
                a.write_model.c_str());
    return 0;
  }
  if (dir.empty()) {
    temp = (std::filesystem::temp_directory_path() /
            ("anomnovic_bench_mae_" + std::to_string(getpid())))
               .string();
    dir = temp;
    if (auto r = testing::write_random_mae(cfg, dir, 20261213); !r) {
      std::fprintf(stderr, "anomnovic bench mae: %s\n", r.error().message.c_str());
      return 1;
    }
  } else {
    auto c = runtime::parse_mae_config(dir + "/config.json");
    if (!c) {
      std::fprintf(stderr, "anomnovic bench mae: %s\n", c.error().message.c_str());
      return 1;
    }
    cfg = *c;
  }
  runtime::MaeOptions mo;
  mo.isa = isa;
  mo.placement = placement;
  mo.max_batch = a.batch;
  auto model_r = runtime::MaeModel::load(dir, **pool, mo);
  if (!model_r) {
    std::fprintf(stderr, "anomnovic bench mae: %s\n", model_r.error().message.c_str());
    return 1;
  }
  runtime::MaeModel& model = **model_r;
  const double flops = cfg.flops() * a.batch;

  std::mt19937 rng(1);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  const std::size_t in_n = model.input_floats_per_item() * static_cast<std::size_t>(a.batch);
  std::vector<float> input(in_n);
  for (float& v : input) v = normal(rng);
  std::memcpy(model.input(), input.data(), in_n * sizeof(float));

  std::printf(
      "anomnovic bench mae: %d enc x %d/%d, %d dec x %d/%d, %d px, patch %d, %d ch; "
      "batch %d, %.2f GFLOP per forward\n",
      cfg.enc_depth, cfg.enc_width, cfg.enc_heads, cfg.dec_depth, cfg.dec_width, cfg.dec_heads,
      cfg.image_size, cfg.patch_size, cfg.out_channels, a.batch, flops / 1e9);
  std::printf("cpu: %s; isa %s; %d threads (%s placement%s)\n", cpu_model().c_str(),
              kernels::to_string(isa), a.threads, a.placement.c_str(),
              a.cpus.empty() ? ", unpinned" : (", cpus " + a.cpus).c_str());
  const double peak = measure_fma_peak_gflops(a.threads, 0.3);
  std::printf("measured FP32 FMA peak, %d threads: %.1f GFLOP/s\n", a.threads, peak);

  bool with_torch = false;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  with_torch = a.baseline == "libtorch";
  torch::set_num_threads(a.threads);
  torch::NoGradGuard no_grad;
  std::shared_ptr<training::TorchMae> tm;
  torch::Tensor tx;
  if (with_torch) {
    tm = std::make_shared<training::TorchMae>(to_torch_config(cfg), 1);
    tm->eval();
    if (auto r = load_into_torch(*tm, dir); !r) {
      std::fprintf(stderr, "anomnovic bench mae: libtorch baseline: %s\n",
                   r.error().message.c_str());
      return 1;
    }
    tx = torch::from_blob(input.data(), {a.batch, cfg.in_channels, cfg.image_size, cfg.image_size})
             .clone();
  }
#else
  if (a.baseline == "libtorch") {
    std::printf("libtorch baseline: not built (libtorch-dev missing at configure time)\n");
  }
#endif

  // ONNX Runtime: same input (the bench's copy), its own output buffer.
  const std::size_t out_n = model.output_floats_per_item() * static_cast<std::size_t>(a.batch);
  std::vector<float> ort_out;
  std::unique_ptr<OrtBaseline> ort;
  if (!a.ort_lib.empty() || !a.ort_model.empty()) {
    if (!OrtBaseline::built()) {
      std::printf(
          "ONNX Runtime baseline: not built (configure with -DANOMNOVIC_ORT_INCLUDE_DIR; "
          "docs/onnxruntime.md)\n");
    } else {
      ort_out.assign(out_n, 0.0f);
      OrtBaseline::Options oo;
      oo.library = a.ort_lib;
      oo.model = a.ort_model;
      oo.threads = a.threads;
      oo.spin = a.ort_spin;
      oo.input_shape = {a.batch, cfg.in_channels, cfg.image_size, cfg.image_size};
      oo.output_shape = {a.batch, cfg.out_channels, cfg.image_size, cfg.image_size};
      oo.input = input.data();
      oo.output = ort_out.data();
      const auto t0 = Clock::now();
      auto o = OrtBaseline::create(oo);
      if (!o) {
        std::fprintf(stderr, "anomnovic bench mae: ONNX Runtime baseline: %s\n",
                     o.error().message.c_str());
        return 1;
      }
      ort = std::move(*o);
      std::printf(
          "ONNX Runtime %s: session %.0f ms; %d intra-op threads, 1 inter-op, sequential, "
          "optimization all, spinning %s\n",
          ort->version().c_str(), ms_since(t0), a.threads, a.ort_spin ? "on" : "off");
    }
  }

  for (int i = 0; i < a.warmup; ++i) model.run(a.batch);
  for (int i = 0; ort && i < a.warmup; ++i) {
    if (auto r = ort->run(); !r) {
      std::fprintf(stderr, "anomnovic bench mae: %s\n", r.error().message.c_str());
      return 1;
    }
  }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  torch::Tensor ty;
  if (with_torch) {
    for (int i = 0; i < a.warmup; ++i) ty = tm->forward(tx);
  }
#endif

  std::vector<double> ours, theirs, ort_ms;
  std::map<std::string, std::vector<double>> node_ms;  // kind -> per-run sum
  model.graph().set_timing(true);
  while (static_cast<int>(ours.size()) < a.runs) {
    for (int i = 0; i < a.block && static_cast<int>(ours.size()) < a.runs; ++i) {
      const auto t0 = Clock::now();
      model.run(a.batch);
      ours.push_back(ms_since(t0));
      std::map<std::string, double> per_kind;
      for (const runtime::NodeTime& nt : model.graph().last_node_times()) {
        per_kind[node_kind(nt.name)] += nt.ns / 1e6;
      }
      for (auto& [k, v] : per_kind) node_ms[k].push_back(v);
    }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
    for (int i = 0; with_torch && i < a.block && static_cast<int>(theirs.size()) < a.runs; ++i) {
      const auto t0 = Clock::now();
      ty = tm->forward(tx);
      theirs.push_back(ms_since(t0));
    }
#endif
    for (int i = 0; ort && i < a.block && static_cast<int>(ort_ms.size()) < a.runs; ++i) {
      const auto t0 = Clock::now();
      const runtime::Result r = ort->run();
      ort_ms.push_back(ms_since(t0));
      if (!r) {
        std::fprintf(stderr, "anomnovic bench mae: %s\n", r.error().message.c_str());
        return 1;
      }
    }
  }

  const Summary so = summarize(ours);
  std::printf("\n%-34s %8s %8s %8s %8s %8s %9s %7s\n", "engine", "min ms", "p50 ms", "p90 ms",
              "p99 ms", "max ms", "GFLOP/s", "peak%");
  auto row = [&](const char* name, const Summary& s) {
    const double gf = flops / (s.p50 * 1e6);
    std::printf("%-34s %8.2f %8.2f %8.2f %8.2f %8.2f %9.1f %6.1f%%\n", name, s.min, s.p50, s.p90,
                s.p99, s.max, gf, 100.0 * gf / peak);
  };
  const std::string ours_name = std::string("anomnovic (") + kernels::to_string(isa) + ")";
  row(ours_name.c_str(), so);
  nlohmann::json j;
  j["bench"] = "mae";
  j["machine"] = machine_facts(kernels::to_string(isa));
  j["config"] = {{"threads", a.threads},
                 {"cpus", a.cpus},
                 {"placement", a.placement},
                 {"batch", a.batch},
                 {"runs", a.runs},
                 {"gflop_per_forward", flops / 1e9},
                 {"model", a.model.empty() ? "paper configuration, random weights" : a.model}};
  j["fma_peak_gflops"] = peak;
  j["anomnovic"] = summary_json(so);
  j["anomnovic"]["gflops_at_p50"] = flops / (so.p50 * 1e6);
  if (!theirs.empty()) {
    const Summary st = summarize(theirs);
    row("libtorch 1.13 (torch::nn, fp32)", st);
    std::printf("ratio libtorch / anomnovic at p50: %.2fx (min: %.2fx)\n", st.p50 / so.p50,
                st.min / so.min);
    j["libtorch"] = summary_json(st);
    j["ratio_libtorch_over_anomnovic_p50"] = st.p50 / so.p50;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
    // Same weights, same input: how far apart are the outputs?
    const torch::Tensor want = ty.contiguous();
    double err = 0, norm = 0;
    const float* w = want.data_ptr<float>();
    for (std::int64_t i = 0; i < want.numel(); ++i) {
      const double d = double(model.output()[i]) - w[i];
      err += d * d;
      norm += double(w[i]) * w[i];
    }
    std::printf("output agreement with libtorch: relative L2 error %.2e\n", std::sqrt(err / norm));
    j["relative_l2_vs_libtorch"] = std::sqrt(err / norm);
#endif
  }
  if (ort && !ort_ms.empty()) {
    const Summary sr = summarize(ort_ms);
    const std::string name =
        "onnxruntime " + ort->version().substr(0, ort->version().find(' ')) + " (CPU EP, fp32)";
    row(name.c_str(), sr);
    std::printf("ratio onnxruntime / anomnovic at p50: %.2fx (min: %.2fx)\n", sr.p50 / so.p50,
                sr.min / so.min);
    // Same weights (exported), same input: relative L2 of ONNX Runtime's output against ours.
    double err = 0, norm = 0, max_abs = 0;
    for (std::size_t i = 0; i < out_n; ++i) {
      const double d = double(ort_out[i]) - model.output()[i];
      err += d * d;
      norm += double(model.output()[i]) * model.output()[i];
      max_abs = std::max(max_abs, std::fabs(d));
    }
    const double rel = norm > 0 ? std::sqrt(err / norm) : std::sqrt(err);
    std::printf("output agreement with onnxruntime: relative L2 error %.2e, max |diff| %.2e\n", rel,
                max_abs);
    j["onnxruntime"] = summary_json(sr);
    j["onnxruntime"]["version"] = ort->version();
    j["onnxruntime"]["spinning"] = a.ort_spin;
    j["onnxruntime"]["model"] = a.ort_model;
    j["ratio_onnxruntime_over_anomnovic_p50"] = sr.p50 / so.p50;
    j["relative_l2_vs_onnxruntime"] = rel;
  }
  std::printf("\nper stage (p50 over runs, ms):\n");
  for (auto& [kind, v] : node_ms) {
    const Summary s = summarize(v);
    std::printf("  %-16s %8.3f  (%4.1f%%)\n", kind.c_str(), s.p50, 100.0 * s.p50 / so.p50);
    j["stages_p50_ms"][kind] = s.p50;
  }
  if (!a.json.empty()) {
    std::ofstream out(a.json);
    out << j.dump(2) << "\n";
    if (!out) {
      std::fprintf(stderr, "anomnovic bench mae: cannot write %s\n", a.json.c_str());
      return 1;
    }
  }
  if (!temp.empty()) std::filesystem::remove_all(temp);
  return 0;
}

}  // namespace

int bench_mae_main(int argc, char** argv) {
  Args a;
  CLI::App app{"MAE forward latency: anomnovic vs libtorch on the same weights"};
  app.add_option("--model", a.model,
                 "Model directory (default: paper configuration, random weights)");
  app.add_option("--isa", a.isa, "scalar, avx2, avx512 (default: best or $ANOMNOVIC_ISA)");
  app.add_option("--threads", a.threads, "Threads for both engines")->check(CLI::Range(1, 256));
  app.add_option("--cpus", a.cpus, "Pin our workers to these CPUs (e.g. 0,1)");
  app.add_option("--placement", a.placement, "static or dynamic")
      ->check(CLI::IsMember({"static", "dynamic"}));
  app.add_option("--runs", a.runs, "Timed runs per engine (>= 50 for p99)")
      ->check(CLI::Range(1, 100000));
  app.add_option("--warmup", a.warmup, "Untimed runs first")->check(CLI::Range(0, 1000));
  app.add_option("--block", a.block, "Runs per engine before switching")
      ->check(CLI::Range(1, 1000));
  app.add_option("--batch", a.batch, "Images per forward")->check(CLI::Range(1, 64));
  app.add_option("--baseline", a.baseline, "libtorch or none")
      ->check(CLI::IsMember({"libtorch", "none"}));
  app.add_option("--json", a.json, "Write the results as JSON");
  app.add_option("--ort-lib", a.ort_lib,
                 "ONNX Runtime library (libonnxruntime.so.1): adds it as an engine "
                 "(docs/onnxruntime.md)");
  app.add_option("--ort-model", a.ort_model,
                 "The same model as ONNX, fixed batch = --batch (tools/export_mae_onnx.py)");
  app.add_option("--ort-spin", a.ort_spin, "ONNX Runtime intra-op spinning, 1 (its default) or 0");
  app.add_option("--write-model", a.write_model,
                 "Write the paper-configuration model with the bench's random weights (the "
                 "default model) to this directory and exit");
  app.add_flag("--no-reexec", a.no_reexec,
               "Do not restart with OMP_WAIT_POLICY=PASSIVE and OPENBLAS_NUM_THREADS=--threads");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  if (a.ort_lib.empty() != a.ort_model.empty()) {
    std::fprintf(stderr, "anomnovic bench mae: --ort-lib and --ort-model go together\n");
    return 2;
  }
  if (a.baseline == "libtorch" && !a.no_reexec) {
    reexec_with_torch_env("mae", a.threads, argc, argv);
  }
  return run(a);
}

}  // namespace anomnovic::bench
