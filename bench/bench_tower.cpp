// bench_tower.cpp: CLIP tower and NOVIC decoder time per crop.
//
// Towers: for each model (SigLIP B/16 224 px, 12 layers; DFN5B H/14 378 px, 32 layers; real
// shapes, seeded random weights written to a temporary safetensors file that both engines read)
// one ClipTower with max_batch = the largest batch, then for each batch: warm up, alternate
// blocks of --block runs of ours and of libtorch until each has --runs samples (both see the
// same foreign load), report min/p50/p90/max per run and p50 per crop, the ratio libtorch/ours
// and the embeddings' agreement.
// Decoder (--decoder): NovicDecoder at the released size (models.md §1.2: H 512, 8 heads, L 6,
// K 128, P 4; V, Cmax and the noun count are not public, so --vocab/--token-length/--nouns,
// defaults 16000 / 12 / 4000 random nouns of 1-6 tokens), beam search K = --beam with guide 'p'
// over the noun trie, all crops of a batch in one generate(). Baseline: the same beam search
// in libtorch ops (torch_decoder.hpp, shared with bench pipeline) the way NOVIC's own code runs it
// (embedding_decoder.py: every step recomputes the whole sequence of every live beam, no KV cache),
// same weights; the top-1 nouns of both are compared.
#include "bench_tower.hpp"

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
#include <nlohmann/json.hpp>
#include <optional>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "machine.hpp"
#include "stats.hpp"

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include <torch/torch.h>

#include "anomnovic/training/torch_clip.hpp"
#include "torch_decoder.hpp"
#endif

namespace anomnovic::bench {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

struct Args {
  std::string isa;
  int threads = 2;
  std::string cpus;
  std::string models = "siglip,dfn5b";
  std::string batches = "1,4,16";
  int layers = 0;  // 0: full depth
  int runs = 5;
  int warmup = 1;
  int block = 2;
  std::string baseline = "libtorch";
  std::string json;
  bool decoder = false;
  int vocab = 16000;
  int token_length = 12;
  int nouns = 4000;
  int beam = 10;
  int decoder_embed = 1024;
  bool no_reexec = false;
};

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

nlohmann::json summary_json(const Summary& s) {
  return {{"min_ms", s.min}, {"p50_ms", s.p50},   {"p90_ms", s.p90},
          {"max_ms", s.max}, {"mean_ms", s.mean}, {"n", s.n}};
}

bool parse_ints(const std::string& text, std::vector<int>* out) {
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    char* end = nullptr;
    const long v = std::strtol(item.c_str(), &end, 10);
    if (item.empty() || *end != '\0' || v < 1 || v > 256) return false;
    out->push_back(static_cast<int>(v));
  }
  return !out->empty();
}

// Seeded weights for every spec, uniform with the std of the golden tests' init (weights
// 1/sqrt(fan_in), norms 1 + 0.1, biases 0.02, tables 0.02, tokens 0.5), as one F32 file.
runtime::Result write_random(const std::vector<runtime::TensorSpec>& specs, const std::string& path,
                             std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<float> u(-1.7320508f, 1.7320508f);  // unit variance
  std::vector<std::vector<float>> data;
  std::vector<runtime::TensorWrite> writes;
  data.reserve(specs.size());
  for (const runtime::TensorSpec& s : specs) {
    std::size_t n = 1;
    for (auto d : s.shape) n *= static_cast<std::size_t>(d);
    const std::string& k = s.name;
    auto ends = [&](const char* suf) {
      const std::size_t l = std::strlen(suf);
      return k.size() >= l && k.compare(k.size() - l, l, suf) == 0;
    };
    const bool norm = k.find("norm") != std::string::npos || k.find("ln_") != std::string::npos;
    float scale = 1.0f, offset = 0.0f;
    if (norm && ends("weight")) {
      scale = 0.1f;
      offset = 1.0f;
    } else if (ends("bias") || ends("pos_embed") || ends("positional_embedding") ||
               k.find("pos_embedding") != std::string::npos) {
      scale = 0.02f;
    } else if (ends("latent") || ends("class_embedding")) {
      scale = 0.5f;
    } else if (ends("visual.proj")) {
      scale = 1.0f / std::sqrt(static_cast<float>(s.shape[0]));
    } else if (s.shape.size() >= 2) {
      std::int64_t fan_in = 1;
      for (std::size_t i = 1; i < s.shape.size(); ++i) fan_in *= s.shape[i];
      scale = 1.0f / std::sqrt(static_cast<float>(fan_in));
    }
    std::vector<float>& v = data.emplace_back(n);
    for (float& x : v) x = offset + scale * u(rng);
    writes.push_back({k, runtime::DType::kF32, s.shape, v.data()});
  }
  return runtime::write_safetensors(path, writes);
}

runtime::ClipTowerConfig model_config(const std::string& name, int layers) {
  runtime::ClipTowerConfig c;
  if (name == "siglip") {  // timm vit_base_patch16_siglip_224 (NOVIC ta4)
    c.arch = runtime::ClipTowerArch::kTimmMap;
    c.image_size = 224;
    c.patch_size = 16;
    c.width = 768;
    c.layers = 12;
    c.head_width = 64;
    c.embed_dim = 768;
    c.layer_norm_eps = 1e-6;
    c.input_mean = {0.5f, 0.5f, 0.5f};
    c.input_std = {0.5f, 0.5f, 0.5f};
  } else {  // dfn5b: apple/DFN5B-CLIP-ViT-H-14-378 (models.md §2.1)
    c.image_size = 378;
    c.patch_size = 14;
    c.width = 1280;
    c.layers = 32;
    c.head_width = 80;
    c.embed_dim = 1024;
    c.quick_gelu = true;
  }
  if (layers > 0) c.layers = layers;
  return c;
}

struct Ctx {
  const Args& a;
  kernels::Isa isa;
  runtime::WorkerPool& pool;
  std::string tmp;
};

int bench_towers(Ctx& x, const std::vector<int>& batches, nlohmann::json* out) {
  std::stringstream ss(x.a.models);
  std::string name;
  const int max_b = *std::max_element(batches.begin(), batches.end());
  while (std::getline(ss, name, ',')) {
    if (name != "siglip" && name != "dfn5b") {
      std::fprintf(stderr, "anomnovic bench tower: --models: unknown '%s' (siglip, dfn5b)\n",
                   name.c_str());
      return 2;
    }
    const runtime::ClipTowerConfig cfg = model_config(name, x.a.layers);
    const std::string path = x.tmp + "/" + name + ".safetensors";
    if (auto r = write_random(runtime::clip_tower_tensor_specs(cfg), path, 20261213); !r) {
      std::fprintf(stderr, "anomnovic bench tower: %s\n", r.error().message.c_str());
      return 1;
    }
    auto st = runtime::SafeTensors::open(path);
    if (!st) {
      std::fprintf(stderr, "anomnovic bench tower: %s\n", st.error().message.c_str());
      return 1;
    }
    runtime::ClipTowerOptions o;
    o.isa = x.isa;
    o.max_batch = max_b;
    auto tower_r = runtime::ClipTower::build(cfg, *st, x.pool, o);
    if (!tower_r) {
      std::fprintf(stderr, "anomnovic bench tower: %s\n", tower_r.error().message.c_str());
      return 1;
    }
    runtime::ClipTower& tower = **tower_r;
    const std::size_t per_item = tower.input_floats_per_item();
    std::vector<float> input(per_item * max_b);
    std::mt19937 rng(7);
    std::normal_distribution<float> normal(0.0f, 1.0f);
    for (float& v : input) v = normal(rng);
    std::memcpy(tower.input(), input.data(), input.size() * sizeof(float));
    std::printf(
        "\n%s: %d px, patch %d, %d tokens, width %d, %d layers, embed %d; weights %.0f MB\n",
        name.c_str(), cfg.image_size, cfg.patch_size, cfg.tokens(), cfg.width, cfg.layers,
        cfg.embed_dim, tower.weight_bytes() / 1e6);
    bool with_torch = false;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
    with_torch = x.a.baseline == "libtorch";
    torch::NoGradGuard no_grad;
    training::TowerWeights tw;
    if (with_torch) {
      auto w = training::load_tower_weights(cfg, *st);
      if (!w) {
        std::fprintf(stderr, "anomnovic bench tower: %s\n", w.error().message.c_str());
        return 1;
      }
      tw = std::move(*w);
    }
#endif
    std::printf("%-6s %-10s %8s %8s %8s %8s %12s\n", "batch", "engine", "min ms", "p50 ms",
                "p90 ms", "max ms", "p50 ms/crop");
    for (int b : batches) {
      std::vector<double> ours, theirs;
      for (int i = 0; i < x.a.warmup; ++i) tower.run(b);
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
      torch::Tensor tx, ty;
      if (with_torch) {
        tx = torch::from_blob(input.data(), {b, 3, cfg.image_size, cfg.image_size}).clone();
        for (int i = 0; i < x.a.warmup; ++i) ty = training::torch_tower_forward(cfg, tw, tx);
      }
#endif
      while (static_cast<int>(ours.size()) < x.a.runs) {
        for (int i = 0; i < x.a.block && static_cast<int>(ours.size()) < x.a.runs; ++i) {
          const auto t0 = Clock::now();
          tower.run(b);
          ours.push_back(ms_since(t0));
        }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
        for (int i = 0; with_torch && i < x.a.block && static_cast<int>(theirs.size()) < x.a.runs;
             ++i) {
          const auto t0 = Clock::now();
          ty = training::torch_tower_forward(cfg, tw, tx);
          theirs.push_back(ms_since(t0));
        }
#endif
      }
      const Summary so = summarize(ours);
      auto row = [&](const char* engine, const Summary& s) {
        std::printf("%-6d %-10s %8.1f %8.1f %8.1f %8.1f %12.2f\n", b, engine, s.min, s.p50, s.p90,
                    s.max, s.p50 / b);
      };
      row("anomnovic", so);
      nlohmann::json r = {{"model", name},
                          {"batch", b},
                          {"layers", cfg.layers},
                          {"anomnovic", summary_json(so)},
                          {"anomnovic_p50_ms_per_crop", so.p50 / b}};
      if (!theirs.empty()) {
        const Summary st2 = summarize(theirs);
        row("libtorch", st2);
        r["libtorch"] = summary_json(st2);
        r["libtorch_p50_ms_per_crop"] = st2.p50 / b;
        r["ratio_libtorch_over_anomnovic_p50"] = st2.p50 / so.p50;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
        const torch::Tensor want = ty.contiguous();
        double err = 0, norm = 0;
        for (std::int64_t i = 0; i < want.numel(); ++i) {
          const double d = double(tower.output()[i]) - want.data_ptr<float>()[i];
          err += d * d;
          norm += double(want.data_ptr<float>()[i]) * want.data_ptr<float>()[i];
        }
        r["relative_l2_vs_libtorch"] = std::sqrt(err / norm);
        std::printf("       ratio libtorch/anomnovic at p50 %.2fx; embeddings rel L2 %.1e\n",
                    st2.p50 / so.p50, std::sqrt(err / norm));
#endif
      }
      (*out)["towers"].push_back(r);
    }
  }
  return 0;
}

int bench_decoder(Ctx& x, const std::vector<int>& batches, nlohmann::json* out) {
  runtime::NovicDecoderConfig c;  // released size (models.md §1.2), V / Cmax from the flags
  c.embed_dim = x.a.decoder_embed;
  c.vocab_size = x.a.vocab;
  c.token_length = x.a.token_length;
  const std::string path = x.tmp + "/decoder.safetensors";
  if (auto r = write_random(runtime::novic_decoder_tensor_specs(c), path, 4); !r) {
    std::fprintf(stderr, "anomnovic bench tower: %s\n", r.error().message.c_str());
    return 1;
  }
  auto st = runtime::SafeTensors::open(path);
  if (!st) {
    std::fprintf(stderr, "anomnovic bench tower: %s\n", st.error().message.c_str());
    return 1;
  }
  const int max_b = *std::max_element(batches.begin(), batches.end());
  runtime::NovicDecoderOptions o;
  o.isa = x.isa;
  o.max_crops = max_b;
  o.max_beams = x.a.beam;
  auto dec_r = runtime::NovicDecoder::build(c, *st, x.pool, o);
  if (!dec_r) {
    std::fprintf(stderr, "anomnovic bench tower: %s\n", dec_r.error().message.c_str());
    return 1;
  }
  runtime::NovicDecoder& dec = **dec_r;
  std::mt19937 rng(11);
  std::uniform_int_distribution<int> tok(1, c.vocab_size - 1);
  std::uniform_int_distribution<int> len(1, std::min(6, c.token_length - 1));
  std::vector<std::vector<int>> nouns(x.a.nouns);
  for (auto& n : nouns) {
    const int l = len(rng);
    for (int i = 0; i < l; ++i) n.push_back(tok(rng));
    n.push_back(0);
  }
  auto trie = runtime::TokenTrie::build(nouns, c.vocab_size, c.token_length);
  if (!trie) {
    std::fprintf(stderr, "anomnovic bench tower: %s\n", trie.error().message.c_str());
    return 1;
  }
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> embeds(static_cast<std::size_t>(max_b) * c.embed_dim);
  for (float& v : embeds) v = normal(rng);
  runtime::NovicBeams beams = dec.make_output();
  runtime::GenerationConfig g;
  g.k = x.a.beam;
  g.guide = runtime::GuideMode::kPlain;
  bool with_torch = false;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  with_torch = x.a.baseline == "libtorch";
  torch::NoGradGuard no_grad;
  std::optional<TorchNovic> tn;
  if (with_torch) {
    auto t = TorchNovic::load(c, *st);
    if (!t) {
      std::fprintf(stderr, "anomnovic bench tower: %s\n", t.error().message.c_str());
      return 1;
    }
    tn = std::move(*t);
  }
#endif
  std::printf(
      "\nNOVIC decoder: F %d, H %d, %d heads, L %d, K %d, P %d, V %d, Cmax %d; %d random nouns "
      "(trie %d nodes); beam %d, guide 'p'; libtorch = NOVIC's way (full recompute per step)\n",
      c.embed_dim, c.hidden_dim, c.num_heads, c.num_layers, c.feedfwd_dim, c.prefix_len,
      c.vocab_size, c.token_length, x.a.nouns, trie->num_nodes(), g.k);
  std::printf("%-6s %-10s %8s %8s %8s %8s %12s %10s\n", "crops", "engine", "min ms", "p50 ms",
              "p90 ms", "max ms", "p50 ms/crop", "mean len");
  for (int b : batches) {
    std::vector<double> ms, tms;
    std::vector<std::vector<int>> theirs;
    for (int i = 0; i < x.a.warmup + x.a.runs; ++i) {  // interleaved one run each
      const auto t0 = Clock::now();
      if (!dec.generate(embeds.data(), b, g, &*trie, &beams)) {
        std::fprintf(stderr, "anomnovic bench tower: generate() refused its arguments\n");
        return 1;
      }
      if (i >= x.a.warmup) ms.push_back(ms_since(t0));
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
      if (with_torch) {
        const torch::Tensor e = torch::from_blob(embeds.data(), {b, c.embed_dim});
        const auto t1 = Clock::now();
        theirs = tn->beam_search(e, g.k, *trie);
        if (i >= x.a.warmup) tms.push_back(ms_since(t1));
      }
#endif
    }
    double mean_len = 0;
    int same = 0;
    for (int i = 0; i < b; ++i) {
      const int len = beams.lengths[static_cast<std::size_t>(i) * beams.k];
      mean_len += len;
      if (!theirs.empty()) {
        std::vector<int> ours;
        for (int t = 0; t < len; ++t)
          if (beams.seq(i, 0)[t] != 0) ours.push_back(beams.seq(i, 0)[t]);
        same += ours == theirs[i];
      }
    }
    mean_len /= b;
    const Summary s = summarize(ms);
    std::printf("%-6d %-10s %8.2f %8.2f %8.2f %8.2f %12.3f %10.2f\n", b, "anomnovic", s.min, s.p50,
                s.p90, s.max, s.p50 / b, mean_len);
    nlohmann::json r = {{"crops", b},
                        {"beam", g.k},
                        {"anomnovic", summary_json(s)},
                        {"anomnovic_p50_ms_per_crop", s.p50 / b},
                        {"top_beam_mean_length", mean_len}};
    if (!tms.empty()) {
      const Summary st2 = summarize(tms);
      std::printf("%-6d %-10s %8.2f %8.2f %8.2f %8.2f %12.3f\n", b, "libtorch", st2.min, st2.p50,
                  st2.p90, st2.max, st2.p50 / b);
      std::printf(
          "       ratio libtorch/anomnovic at p50 %.2fx; same top-1 noun for %d of %d crops\n",
          st2.p50 / s.p50, same, b);
      r["libtorch"] = summary_json(st2);
      r["libtorch_p50_ms_per_crop"] = st2.p50 / b;
      r["ratio_libtorch_over_anomnovic_p50"] = st2.p50 / s.p50;
      r["same_top1_crops"] = same;
    }
    (*out)["decoder"].push_back(r);
  }
  (*out)["decoder_config"] = {
      {"embed_dim", c.embed_dim},
      {"hidden_dim", c.hidden_dim},
      {"heads", c.num_heads},
      {"layers", c.num_layers},
      {"feedfwd", c.feedfwd_dim},
      {"prefix", c.prefix_len},
      {"vocab", c.vocab_size},
      {"token_length", c.token_length},
      {"nouns", x.a.nouns},
      {"baseline", with_torch ? "libtorch, full recompute per step" : "none"}};
  return 0;
}

int run(const Args& a) {
  kernels::Isa isa = kernels::Isa::kScalar;
  const char* isa_error = nullptr;
  if (!kernels::resolve_isa(a.isa, &isa, &isa_error)) {
    std::fprintf(stderr, "anomnovic bench tower: --isa: %s\n", isa_error);
    return 2;
  }
  std::vector<int> batches;
  if (!parse_ints(a.batches, &batches)) {
    std::fprintf(stderr,
                 "anomnovic bench tower: --batches: expected e.g. 1,4,16 (1..256), got '%s'\n",
                 a.batches.c_str());
    return 2;
  }
  runtime::WorkerPoolConfig pc;
  pc.threads = a.threads;
  if (!a.cpus.empty()) {
    if (!runtime::parse_cpu_list(a.cpus, &pc.cpus)) {
      std::fprintf(stderr, "anomnovic bench tower: --cpus: cannot parse '%s'\n", a.cpus.c_str());
      return 2;
    }
    pc.pin_caller = true;
  }
  auto pool = runtime::WorkerPool::create(pc);
  if (!pool) {
    std::fprintf(stderr, "anomnovic bench tower: %s\n", pool.error().message.c_str());
    return 2;
  }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  torch::set_num_threads(a.threads);
#else
  if (a.baseline == "libtorch")
    std::printf("libtorch baseline: not built (libtorch-dev missing at configure time)\n");
#endif
  Ctx x{
      a, isa, **pool,
      (fs::temp_directory_path() / ("anomnovic_bench_tower_" + std::to_string(getpid()))).string()};
  fs::create_directories(x.tmp);
  std::printf("anomnovic bench tower: cpu %s; isa %s; %d threads; %d runs per engine and batch\n",
              cpu_model().c_str(), kernels::to_string(isa), a.threads, a.runs);
  nlohmann::json j;
  j["bench"] = "tower";
  j["machine"] = machine_facts(kernels::to_string(isa));
  j["config"] = {{"threads", a.threads},
                 {"cpus", a.cpus},
                 {"runs", a.runs},
                 {"batches", batches},
                 {"layers", a.layers},
                 {"models", a.models},
                 {"weights", "seeded random, real shapes"}};
  int rc = a.models.empty() ? 0 : bench_towers(x, batches, &j);
  if (rc == 0 && a.decoder) rc = bench_decoder(x, batches, &j);
  fs::remove_all(x.tmp);
  if (rc == 0 && !a.json.empty()) {
    std::ofstream f(a.json);
    f << j.dump(2) << "\n";
    if (!f) {
      std::fprintf(stderr, "anomnovic bench tower: cannot write %s\n", a.json.c_str());
      return 1;
    }
  }
  return rc;
}

}  // namespace

int bench_tower_main(int argc, char** argv) {
  Args a;
  CLI::App app{"CLIP tower time per crop (ours vs libtorch) and the NOVIC decoder's beam search"};
  app.add_option("--isa", a.isa, "scalar, avx2, avx512 (default: best or $ANOMNOVIC_ISA)");
  app.add_option("--threads", a.threads, "Threads for both engines")->check(CLI::Range(1, 256));
  app.add_option("--cpus", a.cpus, "Pin our workers to these CPUs (e.g. 0,1)");
  app.add_option("--models", a.models, "Comma list of siglip, dfn5b (empty: none)");
  app.add_option("--batches", a.batches, "Comma list of batch sizes (crops per run)");
  app.add_option("--layers", a.layers, "Override the depth (0: full, 12 / 32; smoke runs)")
      ->check(CLI::Range(0, 64));
  app.add_option("--runs", a.runs, "Timed runs per engine and batch")->check(CLI::Range(1, 100000));
  app.add_option("--warmup", a.warmup, "Untimed runs first")->check(CLI::Range(0, 1000));
  app.add_option("--block", a.block, "Runs per engine before switching")
      ->check(CLI::Range(1, 1000));
  app.add_option("--baseline", a.baseline, "libtorch or none")
      ->check(CLI::IsMember({"libtorch", "none"}));
  app.add_option("--json", a.json, "Write the results as JSON");
  app.add_flag("--decoder", a.decoder, "Also time the NOVIC decoder's beam search per crop");
  app.add_option("--vocab", a.vocab, "Decoder vocabulary V (compact ids)")
      ->check(CLI::Range(2, 49408));
  app.add_option("--token-length", a.token_length, "Decoder Cmax")->check(CLI::Range(2, 77));
  app.add_option("--nouns", a.nouns, "Random nouns in the guide trie")
      ->check(CLI::Range(1, 1000000));
  app.add_option("--beam", a.beam, "Beam width")->check(CLI::Range(1, 64));
  app.add_option("--decoder-embed", a.decoder_embed,
                 "Decoder input width F (1024 DFN5B, 768 SigLIP)")
      ->check(CLI::Range(1, 16384));
  app.add_flag("--no-reexec", a.no_reexec, "Do not restart with OMP_WAIT_POLICY=PASSIVE");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  // libtorch's OpenMP workers spin after each forward unless told otherwise, which would
  // steal the cores from our runs interleaved with its; the policy is read at library load.
  if (a.baseline == "libtorch" && !a.no_reexec && std::getenv("OMP_WAIT_POLICY") == nullptr) {
    setenv("OMP_WAIT_POLICY", "PASSIVE", 1);
    std::vector<char*> args;
    std::string self = "/proc/self/exe", name = "tower";
    args.push_back(self.data());
    args.push_back(name.data());
    for (int i = 1; i < argc; ++i) args.push_back(argv[i]);
    args.push_back(nullptr);
    execv(self.c_str(), args.data());
    std::fprintf(stderr, "anomnovic bench tower: re-exec failed, continuing as is\n");
  }
#endif
  return run(a);
}

}  // namespace anomnovic::bench
