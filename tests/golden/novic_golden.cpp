// novic_golden.cpp: see novic_golden.hpp.
#include "novic_golden.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <regex>

namespace anomnovic::novic_golden {

using runtime::GuideMode;
using runtime::NovicDecoder;
using runtime::TokenTrie;

Fixture load_fixture(const std::string& config_json, const std::string& weights,
                     const std::string& fixture_dir) {
  Fixture f;
  auto cfg = runtime::parse_novic_decoder_config(config_json);
  EXPECT_TRUE(cfg) << cfg.error().message;
  if (cfg) f.cfg = *cfg;
  auto vocab = runtime::parse_novic_vocab(config_json, f.cfg);
  EXPECT_TRUE(vocab) << vocab.error().message;
  if (vocab) f.vocab = *vocab;
  auto st = runtime::SafeTensors::open(weights);
  EXPECT_TRUE(st) << st.error().message;
  if (st) f.st = std::make_unique<runtime::SafeTensors>(std::move(*st));
  std::ifstream in(fixture_dir + "/outputs.json");
  f.outputs = nlohmann::json::parse(in);
  auto e = runtime::read_npy_f32(fixture_dir + "/embeds.npy");
  EXPECT_TRUE(e) << e.error().message;
  if (e) f.embeds = *e;
  return f;
}

std::unique_ptr<runtime::WorkerPool> make_pool(int threads) {
  runtime::WorkerPoolConfig pc;
  pc.threads = threads;
  auto p = runtime::WorkerPool::create(pc);
  EXPECT_TRUE(p);
  return std::move(*p);
}

// The largest beam width of the fixture's runs (10 for NOVIC's default).
int max_run_k(const Fixture& f) {
  int k = 1;
  for (const auto& [name, run] : f.outputs["runs"].items()) {
    k = std::max(k, static_cast<int>(run["scores"][0].size()));
  }
  return k;
}

// Sized for all the fixture's embeddings and its widest run unless given.
std::unique_ptr<NovicDecoder> make_decoder(const Fixture& f, runtime::WorkerPool& pool,
                                           int max_crops, int max_beams) {
  if (!f.st) {
    ADD_FAILURE() << "no weights loaded";
    return nullptr;
  }
  if (max_crops == 0) max_crops = static_cast<int>(f.embeds.shape[0]);
  if (max_beams == 0) max_beams = max_run_k(f);
  auto d = NovicDecoder::build(
      f.cfg, *f.st, pool,
      {.isa = kernels::best_isa(), .max_crops = max_crops, .max_beams = max_beams});
  EXPECT_TRUE(d) << d.error().message;
  if (!d) return nullptr;
  return std::move(*d);
}

// Parses a GenerationConfig name `{greedy|beam}_k{K}_vnone_g{n|p|r}_t{T}_a0[+prompt{N}]`;
// false for what this runtime does not implement ('all', a vocab prior, length normalisation).
bool parse_run_name(const std::string& name, RunSpec* spec) {
  static const std::regex re(
      R"(^(greedy|beam|all)_k(\d+)_v(\w+)_g([npr])_t([0-9.]+)_a([0-9.]+)(\+prompt(\d+))?$)");
  std::smatch m;
  if (!std::regex_match(name, m, re)) return false;
  if (m[1] == "all" || m[3] != "none" || std::stod(m[6]) != 0.0) return false;
  spec->name = name;
  spec->k = std::stoi(m[2]);
  spec->guide = m[4] == "n"   ? GuideMode::kNone
                : m[4] == "p" ? GuideMode::kPlain
                              : GuideMode::kRenorm;
  spec->temperature = std::stof(m[5]);
  spec->prompted = m[7].matched;
  spec->guide_key = m[7].matched ? "guide" + m[8].str() : "";
  return true;
}

static std::vector<std::string> guide_names(const Fixture& f, const std::string& key) {
  if (key.empty()) return f.vocab.nouns;
  std::vector<std::string> out;
  for (const auto& noun : f.outputs[key]) out.push_back(noun.get<std::string>());
  return out;
}

std::vector<std::vector<int>> guide_tokens(const Fixture& f, const std::string& key) {
  if (key.empty()) return f.vocab.tokens;
  std::vector<std::vector<int>> out;
  for (const auto& noun : f.outputs[key]) {
    const std::string s = noun.get<std::string>();
    for (std::size_t i = 0; i < f.vocab.nouns.size(); ++i) {
      if (f.vocab.nouns[i] == s) out.push_back(f.vocab.tokens[i]);
    }
  }
  EXPECT_EQ(out.size(), f.outputs[key].size()) << "guide nouns not in the model vocabulary";
  return out;
}

static std::string no_spaces(std::string s) {
  s.erase(std::remove(s.begin(), s.end(), ' '), s.end());
  return s;
}

void check_run(const Fixture& f, NovicDecoder& dec, const RunSpec& spec) {
  SCOPED_TRACE(spec.name);
  ASSERT_TRUE(f.outputs["runs"].contains(spec.name));
  const auto& run = f.outputs["runs"][spec.name];
  const auto gt = guide_tokens(f, spec.guide_key);
  const auto names = guide_names(f, spec.guide_key);
  auto trie = TokenTrie::build(gt, f.cfg.vocab_size, f.cfg.token_length);
  ASSERT_TRUE(trie) << trie.error().message;
  runtime::NovicBeams out = dec.make_output();
  const int B = static_cast<int>(f.embeds.shape[0]);
  ASSERT_TRUE(
      dec.generate(f.embeds.data.data(), B, {spec.k, spec.guide, spec.temperature}, &*trie, &out));
  int neginf = 0;
  for (int b = 0; b < B; ++b) {
    ASSERT_EQ(static_cast<int>(run["scores"][b].size()), spec.k);
    for (int j = 0; j < spec.k; ++j) {
      const auto& want_s = run["scores"][b][j];
      const float got = out.scores[b * spec.k + j];
      if (want_s.is_string() || !std::isfinite(want_s.get<double>())) {
        // -inf beams (fewer live guides than K): compare only their count.
        ++neginf;
        EXPECT_TRUE(std::isinf(got) && got < 0) << "sample " << b << " beam " << j;
        continue;
      }
      EXPECT_NEAR(got, want_s.get<double>(), kScoreTol) << "sample " << b << " beam " << j;
      EXPECT_NEAR(out.probs[b * spec.k + j], std::exp(want_s.get<double>()),
                  1e-4 * std::exp(want_s.get<double>()) + 1e-12);
      const auto& want_t = run["tokens"][b][j];
      const int* seq = out.seq(b, j);
      for (int cidx = 0; cidx < f.cfg.token_length; ++cidx) {
        const int want = cidx < static_cast<int>(want_t.size()) ? want_t[cidx].get<int>() : 0;
        EXPECT_EQ(seq[cidx], want) << "sample " << b << " beam " << j << " column " << cidx;
      }
      if (spec.guide != GuideMode::kNone && out.targets[b * spec.k + j] >= 0) {
        const std::string pred = run["preds"][b][j].get<std::string>();
        const auto& tok = gt[out.targets[b * spec.k + j]];
        EXPECT_EQ(std::vector<int>(seq, seq + tok.size()), tok) << pred;
        // The trie leaf names the noun: no detokenizer needed for guided output. Upstream's
        // detokenised preds space out punctuation ("baby - walker" for "baby-walker"), so
        // compare without spaces.
        EXPECT_EQ(no_spaces(names[out.targets[b * spec.k + j]]), no_spaces(pred))
            << "sample " << b << " beam " << j;
      }
    }
  }
  EXPECT_EQ(neginf, run["num_neginf_scores"].get<int>());
}

std::vector<std::string> check_all_runs(const Fixture& f, NovicDecoder& dec) {
  std::vector<std::string> checked;
  for (const auto& [name, run] : f.outputs["runs"].items()) {
    RunSpec spec;
    if (!parse_run_name(name, &spec)) continue;
    bool nan = false;
    for (const auto& row : run["scores"]) {
      for (const auto& v : row) nan = nan || (v.is_string() && v.get<std::string>() == "nan");
    }
    if (nan) continue;
    check_run(f, dec, spec);
    checked.push_back(name);
  }
  return checked;
}

}  // namespace anomnovic::novic_golden
