// Golden: the NOVIC token decoder and its generation against the upstream fixtures in
// shared/fixtures/novic-decoder (NOVIC's own PrefixedIterDecoder, generate, generate_beam;
// README.md there). Every dimension is read from the fixture files.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <random>
#include <regex>

#include "alloc_counter.hpp"
#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/npy.hpp"
#include "novic_golden.hpp"

namespace anomnovic {
namespace {

using runtime::GenerationConfig;
using runtime::GuideMode;
using runtime::NovicDecoder;
using runtime::NovicDecoderConfig;
using runtime::TokenTrie;

const std::string kDir = ANOMNOVIC_NOVIC_FIXTURE_DIR;

using novic_golden::Fixture;
using novic_golden::guide_tokens;
using novic_golden::kAtol;
using novic_golden::kRtol;
using novic_golden::kScoreTol;
using novic_golden::make_decoder;
using novic_golden::make_pool;

bool have_fixture() { return std::filesystem::exists(kDir + "/decoder.safetensors"); }

#define SKIP_WITHOUT_FIXTURE()                          \
  if (!have_fixture())                                  \
  GTEST_SKIP() << "fixture directory missing: " << kDir \
               << " (shared/fixtures/novic-decoder next to the repo)"

Fixture load_fixture() {
  return novic_golden::load_fixture(kDir + "/config.json", kDir + "/decoder.safetensors", kDir);
}

double max_excess(const float* got, const float* want, std::size_t n) {
  double worst = 0;  // max over elements of |d| - (atol + rtol |want|); <= 0 passes
  double first = -1e30;
  for (std::size_t i = 0; i < n; ++i) {
    const double d = std::fabs(static_cast<double>(got[i]) - want[i]);
    first = std::max(first, d - (kAtol + kRtol * std::fabs(want[i])));
    worst = std::max(worst, d);
  }
  (void)worst;
  return first;
}

TEST(NovicDecoderGolden, ConfigMatchesCheckpointShapes) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  // Every size read from config.json agrees with the tensor shapes in the checkpoint.
  const auto* mlp = f.st->find("embed_mlp.mlp.0.weight");
  const auto* tied = f.st->find("logits_linear.weight");
  const auto* pos = f.st->find("pos_embedding.embedding.weight");
  ASSERT_TRUE(mlp && tied && pos);
  EXPECT_EQ(mlp->shape[0], std::int64_t{f.cfg.prefix_len} * f.cfg.hidden_dim);
  EXPECT_EQ(mlp->shape[1], f.cfg.embed_dim);
  EXPECT_EQ(tied->shape[0], f.cfg.vocab_size);
  EXPECT_EQ(pos->shape[0], f.cfg.max_positions());
  auto inferred = runtime::infer_novic_decoder_config(*f.st, f.cfg.num_heads);
  ASSERT_TRUE(inferred) << inferred.error().message;
  EXPECT_EQ(inferred->embed_dim, f.cfg.embed_dim);
  EXPECT_EQ(inferred->hidden_dim, f.cfg.hidden_dim);
  EXPECT_EQ(inferred->num_layers, f.cfg.num_layers);
  EXPECT_EQ(inferred->feedfwd_dim, f.cfg.feedfwd_dim);
  EXPECT_EQ(inferred->prefix_len, f.cfg.prefix_len);
  EXPECT_EQ(inferred->vocab_size, f.cfg.vocab_size);
  EXPECT_EQ(inferred->token_length, f.cfg.token_length);
  EXPECT_EQ(f.vocab.nouns.size(), f.vocab.tokens.size());
  EXPECT_GT(f.vocab.nouns.size(), 0u);
}

TEST(NovicDecoderGolden, TeacherForcedLogitsAndActivations) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  auto pool = make_pool(1);
  auto dec = make_decoder(f, *pool);
  const NovicDecoderConfig& c = f.cfg;
  auto logits = runtime::read_npy_f32(kDir + "/teacher_forced_logits.npy");
  ASSERT_TRUE(logits) << logits.error().message;
  std::map<std::string, runtime::NpyArray> acts;
  for (std::string name : {"tf_prefix", "tf_input", "tf_final_norm"}) {
    auto a = runtime::read_npy_f32(kDir + "/" + name + ".npy");
    ASSERT_TRUE(a) << a.error().message;
    acts[name] = *a;
  }
  std::vector<runtime::NpyArray> layers;
  for (int l = 0; l < c.num_layers; ++l) {
    auto a = runtime::read_npy_f32(kDir + "/tf_layer" + std::to_string(l) + ".npy");
    ASSERT_TRUE(a) << a.error().message;
    layers.push_back(*a);
  }
  const int B = static_cast<int>(f.embeds.shape[0]);
  const int P = c.prefix_len, H = c.hidden_dim, V = c.vocab_size, T = c.token_length;
  const int S = c.max_positions();
  ASSERT_EQ(logits->shape, (std::vector<std::int64_t>{B, T, V}));
  ASSERT_EQ(acts["tf_input"].shape, (std::vector<std::int64_t>{B, S, H}));
  const auto& target = f.outputs["teacher_forcing"]["target"];
  std::vector<float> got(static_cast<std::size_t>(T) * V), prefix(P * H), input(S * H),
      lay(static_cast<std::size_t>(c.num_layers) * S * H), fnorm(S * H);
  runtime::NovicCapture cap{prefix.data(), input.data(), lay.data(), fnorm.data()};
  for (int b = 0; b < B; ++b) {
    std::vector<int> tokens;
    for (int i = 0; i < T - 1; ++i) tokens.push_back(target[b][i].get<int>());
    dec->forward_full(f.embeds.data.data() + b * c.embed_dim, tokens.data(), T - 1, got.data(),
                      &cap);
    EXPECT_LE(max_excess(got.data(), logits->data.data() + std::size_t(b) * T * V, T * V), 0)
        << "logits, sample " << b;
    EXPECT_LE(max_excess(prefix.data(), acts["tf_prefix"].data.data() + b * P * H, P * H), 0)
        << "prefix, sample " << b;
    EXPECT_LE(max_excess(input.data(), acts["tf_input"].data.data() + b * S * H, S * H), 0)
        << "input, sample " << b;
    for (int l = 0; l < c.num_layers; ++l) {
      EXPECT_LE(max_excess(lay.data() + l * S * H, layers[l].data.data() + b * S * H, S * H), 0)
          << "layer " << l << ", sample " << b;
    }
    EXPECT_LE(max_excess(fnorm.data(), acts["tf_final_norm"].data.data() + b * S * H, S * H), 0)
        << "final norm, sample " << b;
  }
}

TEST(NovicDecoderGolden, KvCacheStepsEqualFullRecompute) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  auto pool = make_pool(2);
  auto dec = make_decoder(f, *pool);
  const NovicDecoderConfig& c = f.cfg;
  const int B = static_cast<int>(f.embeds.shape[0]);
  const int V = c.vocab_size, T = c.token_length, P = c.prefix_len;
  const auto& target = f.outputs["teacher_forcing"]["target"];
  // All B sequences step together (slots 0..B-1); compare with B single full recomputes.
  std::vector<float> full(static_cast<std::size_t>(B) * T * V);
  for (int b = 0; b < B; ++b) {
    std::vector<int> tokens;
    for (int i = 0; i < T - 1; ++i) tokens.push_back(target[b][i].get<int>());
    dec->forward_full(f.embeds.data.data() + b * c.embed_dim, tokens.data(), T - 1,
                      full.data() + std::size_t(b) * T * V);
  }
  std::vector<int> slots(B), toks(B);
  for (int b = 0; b < B; ++b) slots[b] = b;
  dec->prefill(f.embeds.data.data(), B, slots.data());
  // Same math, different row grouping in the GEMMs and attention: float32 round-off only.
  constexpr double kTol = 2e-5;
  for (int step = 0; step < T; ++step) {
    if (step > 0) {
      for (int b = 0; b < B; ++b) toks[b] = target[b][step - 1].get<int>();
      dec->step(B, slots.data(), toks.data(), P + step - 1);
    }
    double worst = 0;
    for (int b = 0; b < B; ++b) {
      for (int v = 0; v < V; ++v) {
        worst = std::max(worst, std::fabs(double(dec->logits()[b * V + v]) -
                                          full[(std::size_t(b) * T + step) * V + v]));
      }
    }
    EXPECT_LE(worst, kTol) << "step " << step;
  }
}

TEST(NovicDecoderGolden, GenerationMatchesUpstream) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  auto pool = make_pool(2);
  auto dec = make_decoder(f, *pool);
  // Every run this runtime implements; upstream's degenerate all-NaN run is checked by
  // DegenerateRenormPromptRunGivesSaneResult instead.
  const auto checked = novic_golden::check_all_runs(f, *dec);
  std::string list;
  for (const auto& name : checked) list += " " + name;
  std::printf("checked %zu runs:%s\n", checked.size(), list.c_str());
  EXPECT_GE(checked.size(), 6u);  // greedy and beam, modes n/p/r, at least
}

TEST(NovicDecoderGolden, DegenerateRenormPromptRunGivesSaneResult) {
  SKIP_WITHOUT_FIXTURE();
  // Upstream's beam_k10_vnone_gr_t1_a0+prompt5 is all NaN (fixtures/README.md). Ours: with a
  // width >= the number of guides, beam search keeps every live path, so it is exhaustive and
  // its finite beams equal the upstream 'all' run (every guide scored by teacher forcing, top
  // k); the remaining beams are -inf.
  Fixture f = load_fixture();
  auto pool = make_pool(1);
  auto dec = make_decoder(f, *pool);
  const int K = dec->options().max_beams;
  int checked = 0;
  for (const auto& [name, all] : f.outputs["runs"].items()) {
    static const std::regex re(R"(^all_k(\d+)_vnone_gr_t1_a0\+prompt(\d+)$)");
    std::smatch m;
    if (!std::regex_match(name, m, re)) continue;
    const std::string key = "guide" + m[2].str();
    const auto gt = guide_tokens(f, key);
    if (static_cast<int>(gt.size()) > K) continue;
    SCOPED_TRACE(name);
    auto trie = TokenTrie::build(gt, f.cfg.vocab_size, f.cfg.token_length);
    ASSERT_TRUE(trie);
    runtime::NovicBeams out = dec->make_output();
    const int B = static_cast<int>(f.embeds.shape[0]);
    ASSERT_TRUE(
        dec->generate(f.embeds.data.data(), B, {K, GuideMode::kRenorm, 1.0f}, &*trie, &out));
    const int kall = std::stoi(m[1]);
    for (int b = 0; b < B; ++b) {
      int finite = 0;
      for (int j = 0; j < K; ++j) finite += std::isfinite(out.scores[b * K + j]) ? 1 : 0;
      EXPECT_EQ(finite, static_cast<int>(gt.size())) << "sample " << b;
      for (int j = 0; j < std::min(finite, kall); ++j) {
        EXPECT_NEAR(out.scores[b * K + j], all["scores"][b][j].get<double>(), kScoreTol);
        const auto& want = all["tokens"][b][j];
        for (std::size_t cidx = 0; cidx < want.size() && cidx < std::size_t(out.cmax); ++cidx) {
          EXPECT_EQ(out.seq(b, j)[cidx], want[cidx].get<int>()) << "sample " << b << " beam " << j;
        }
      }
    }
    ++checked;
  }
  if (checked == 0) GTEST_SKIP() << "no all_k*_gr+prompt run with a guide list <= max_beams";
}

TEST(NovicDecoderGolden, BatchEqualsOneAtATimeAndThreadCountInvariant) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  auto pool1 = make_pool(1);
  auto pool2 = make_pool(2);
  auto dec1 = make_decoder(f, *pool1);
  auto dec2 = make_decoder(f, *pool2);
  auto trie = TokenTrie::build(f.vocab.tokens, f.cfg.vocab_size, f.cfg.token_length);
  ASSERT_TRUE(trie);
  const int B = static_cast<int>(f.embeds.shape[0]);
  const int K = 10;
  runtime::NovicBeams batch = dec2->make_output(), one = dec1->make_output();
  ASSERT_TRUE(
      dec2->generate(f.embeds.data.data(), B, {K, GuideMode::kPlain, 1.0f}, &*trie, &batch));
  for (int b = 0; b < B; ++b) {
    ASSERT_TRUE(dec1->generate(f.embeds.data.data() + b * f.cfg.embed_dim, 1,
                               {K, GuideMode::kPlain, 1.0f}, &*trie, &one));
    for (int j = 0; j < K; ++j) {
      // Kernels are deterministic per output element; only the GEMM row count differs, so
      // allow float round-off of the log-prob sums.
      EXPECT_NEAR(one.scores[j], batch.scores[b * K + j], 1e-5) << "sample " << b;
      for (int cidx = 0; cidx < one.cmax; ++cidx) {
        EXPECT_EQ(one.seq(0, j)[cidx], batch.seq(b, j)[cidx]) << "sample " << b << " beam " << j;
      }
    }
  }
}

TEST(NovicDecoderGolden, NoHeapAllocationDuringGeneration) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  auto pool = make_pool(2);
  auto dec = make_decoder(f, *pool);
  auto trie = TokenTrie::build(f.vocab.tokens, f.cfg.vocab_size, f.cfg.token_length);
  ASSERT_TRUE(trie);
  runtime::NovicBeams out = dec->make_output();
  const int B = static_cast<int>(f.embeds.shape[0]);
  ASSERT_TRUE(dec->generate(f.embeds.data.data(), B, {10, GuideMode::kPlain, 1.0f}, &*trie, &out));
  std::uint64_t allocs = 0;
  {
    testing::AllocCounter counter;
    for (GuideMode g : {GuideMode::kPlain, GuideMode::kRenorm, GuideMode::kNone}) {
      for (int k : {1, 3, 10}) {
        if (!dec->generate(f.embeds.data.data(), B, {k, g, 1.0f}, &*trie, &out)) allocs += 1000;
      }
    }
    allocs += counter.allocations();
  }
  EXPECT_EQ(allocs, 0u);
}

std::string temp_dir() {
  auto dir =
      std::filesystem::temp_directory_path() / ("novic_decoder_test_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  return dir.string();
}

TEST(NovicDecoderGolden, BadInputsGiveClearErrors) {
  SKIP_WITHOUT_FIXTURE();
  Fixture f = load_fixture();
  auto pool = make_pool(1);
  // 1. Missing tensor: rewrite the checkpoint without linear1 of the last layer.
  const std::string missing =
      "transformer.layers." + std::to_string(f.cfg.num_layers - 1) + ".linear1.weight";
  std::vector<std::vector<float>> data;
  std::vector<runtime::TensorWrite> writes;
  for (const auto& t : f.st->tensors()) {
    if (t.name == missing) continue;
    data.emplace_back(static_cast<std::size_t>(t.numel()));
    ASSERT_TRUE(f.st->read_f32(t, data.back().data()));
  }
  std::size_t di = 0;
  for (const auto& t : f.st->tensors()) {
    if (t.name == missing) continue;
    writes.push_back({t.name, runtime::DType::kF32, t.shape, data[di++].data()});
  }
  const std::string dir = temp_dir();
  ASSERT_TRUE(runtime::write_safetensors(dir + "/model.safetensors", writes));
  std::filesystem::copy_file(kDir + "/config.json", dir + "/config.json",
                             std::filesystem::copy_options::overwrite_existing);
  auto bad = NovicDecoder::load(dir, *pool, {.isa = kernels::best_isa()});
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find(missing), std::string::npos) << bad.error().message;

  // 2. Wrong vocab size in the config: the tied logits tensor's shape no longer matches.
  NovicDecoderConfig wrong = f.cfg;
  wrong.vocab_size += 7;
  auto bad2 = NovicDecoder::build(wrong, *f.st, *pool, {.isa = kernels::best_isa()});
  ASSERT_FALSE(bad2);
  EXPECT_EQ(bad2.error().code, runtime::Status::kShapeMismatch);
  EXPECT_NE(bad2.error().message.find("logits_linear.weight"), std::string::npos)
      << bad2.error().message;

  // 3. Guide tokens outside the vocabulary, without end token, too long.
  auto t1 = TokenTrie::build(std::vector<std::vector<int>>{{f.cfg.vocab_size, 0}}, f.cfg.vocab_size,
                             f.cfg.token_length);
  ASSERT_FALSE(t1);
  EXPECT_NE(t1.error().message.find("outside"), std::string::npos) << t1.error().message;
  auto t2 =
      TokenTrie::build(std::vector<std::vector<int>>{{1, 2}}, f.cfg.vocab_size, f.cfg.token_length);
  ASSERT_FALSE(t2);
  auto t3 = TokenTrie::build(std::vector<std::vector<int>>{std::vector<int>(f.cfg.token_length, 1)},
                             f.cfg.vocab_size, f.cfg.token_length);
  ASSERT_FALSE(t3);

  // 4. A vocab list checked against the config's vocab size.
  NovicDecoderConfig small = f.cfg;
  small.vocab_size = 10;
  auto v = runtime::parse_novic_vocab(kDir + "/config.json", small);
  ASSERT_FALSE(v);
  EXPECT_NE(v.error().message.find("vocab_size"), std::string::npos) << v.error().message;

  // 5. generate() argument checks: K beyond max_beams, guided without a trie.
  auto dec = make_decoder(f, *pool, 2, 3);
  runtime::NovicBeams out = dec->make_output();
  EXPECT_FALSE(dec->generate(f.embeds.data.data(), 1, {4, GuideMode::kNone, 1.0f}, nullptr, &out));
  EXPECT_FALSE(dec->generate(f.embeds.data.data(), 3, {3, GuideMode::kNone, 1.0f}, nullptr, &out));
  EXPECT_FALSE(dec->generate(f.embeds.data.data(), 1, {3, GuideMode::kPlain, 1.0f}, nullptr, &out));
  EXPECT_TRUE(dec->generate(f.embeds.data.data(), 1, {3, GuideMode::kNone, 1.0f}, nullptr, &out));
  std::filesystem::remove_all(dir);
}

// Not a check (disabled; run with --gtest_also_run_disabled_tests
// --gtest_filter=NovicDecoderTiming.*): prints the decoder cost per crop at beam 10 for the
// paper-size decoder (F 1024, H 512, 8 heads, 6 layers, FF 128, P 4) with random weights, V and
// Cmax as below.
TEST(NovicDecoderTiming, DISABLED_PaperSizeBeam10PerCrop) {
  NovicDecoderConfig c;
  c.embed_dim = 1024;
  c.hidden_dim = 512;
  c.num_heads = 8;
  c.num_layers = 6;
  c.feedfwd_dim = 128;
  c.prefix_len = 4;
  c.vocab_size = 8192;
  c.token_length = 8;
  std::mt19937 rng(7);
  std::normal_distribution<float> nd(0.0f, 0.05f);
  std::vector<std::vector<float>> data;
  std::vector<runtime::TensorWrite> writes;
  for (const auto& s : runtime::novic_decoder_tensor_specs(c)) {
    std::size_t n = 1;
    for (auto d : s.shape) n *= static_cast<std::size_t>(d);
    data.emplace_back(n);
    for (auto& x : data.back()) x = nd(rng) + (s.shape.size() == 1 ? 1.0f : 0.0f);
    writes.push_back({s.name, runtime::DType::kF32, s.shape, data.back().data()});
  }
  const std::string dir = temp_dir();
  ASSERT_TRUE(runtime::write_safetensors(dir + "/timing.safetensors", writes));
  auto st = runtime::SafeTensors::open(dir + "/timing.safetensors");
  ASSERT_TRUE(st);
  // Guide: 4000 random targets of 1..6 tokens.
  std::vector<std::vector<int>> targets;
  std::uniform_int_distribution<int> tok(1, c.vocab_size - 1), len(1, c.token_length - 2);
  for (int i = 0; i < 4000; ++i) {
    std::vector<int> t(len(rng));
    for (auto& x : t) x = tok(rng);
    t.push_back(0);
    targets.push_back(t);
  }
  auto trie = TokenTrie::build(targets, c.vocab_size, c.token_length);
  ASSERT_TRUE(trie);
  std::vector<float> emb(static_cast<std::size_t>(8) * c.embed_dim);
  for (auto& x : emb) x = nd(rng);
  for (int threads : {1, 2}) {
    auto pool = make_pool(threads);
    auto dec = NovicDecoder::build(c, *st, *pool, {.isa = kernels::best_isa(), .max_crops = 8});
    ASSERT_TRUE(dec) << dec.error().message;
    runtime::NovicBeams out = (*dec)->make_output();
    for (int n : {1, 8}) {
      (*dec)->generate(emb.data(), n, {10, GuideMode::kPlain, 1.0f}, &*trie, &out);
      const int reps = 5;
      const auto t0 = std::chrono::steady_clock::now();
      for (int r = 0; r < reps; ++r) {
        (*dec)->generate(emb.data(), n, {10, GuideMode::kPlain, 1.0f}, &*trie, &out);
      }
      const double ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count() /
          reps;
      std::printf(
          "[timing] threads %d, %d crop(s) per call, beam 10, mode p: %.2f ms/call, "
          "%.2f ms/crop\n",
          threads, n, ms, ms / n);
    }
  }
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace anomnovic
