// `anomnovic infer decoder` end to end on the novic-decoder fixture: the executable's top nouns,
// tokens and probabilities equal NOVIC's own (outputs.json runs), prompt-free and prompted, and
// bad input exits non-zero with a message naming the file or field.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/npy.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

struct RunResult {
  int exit_code;
  std::string out;  // stdout
  std::string err;  // stderr
};

std::string slurp(const std::string& path) {
  std::ifstream in(path);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

class InferDecoderTest : public ::testing::Test {
 protected:
  void SetUp() override {
    fixtures_ = ANOMNOVIC_FIXTURES_DIR;
    if (!fs::exists(fixtures_ + "/novic-decoder/config.json") ||
        !fs::exists(fixtures_ + "/clip-bpe/bpe_simple_vocab_16e6.txt.gz")) {
      GTEST_SKIP() << "fixtures not found at " << fixtures_
                   << " (need novic-decoder/ and clip-bpe/)";
    }
    dir_ = (fs::temp_directory_path() / ("anomnovic_infdec_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    fs::create_directories(dir_ + "/model");
    // The decoder-only model directory of docs/novic.md: the fixture's config.json is a valid
    // config; its checkpoint is decoder.safetensors, named model.safetensors in a model dir.
    fs::copy_file(fixtures_ + "/novic-decoder/config.json", dir_ + "/model/config.json");
    fs::copy_file(fixtures_ + "/novic-decoder/decoder.safetensors",
                  dir_ + "/model/model.safetensors");
    std::ifstream in(fixtures_ + "/novic-decoder/outputs.json");
    outputs_ = nlohmann::json::parse(in);
    std::ifstream cin(fixtures_ + "/novic-decoder/config.json");
    config_ = nlohmann::json::parse(cin);
  }
  void TearDown() override {
    if (!dir_.empty()) fs::remove_all(dir_);
  }

  RunResult run(const std::string& args) const {
    const std::string out = dir_ + "/stdout.txt", err = dir_ + "/stderr.txt";
    const std::string cmd =
        std::string(ANOMNOVIC_CLI_PATH) + " infer decoder " + args + " >" + out + " 2>" + err;
    const int status = std::system(cmd.c_str());
    return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, slurp(out), slurp(err)};
  }
  std::string embeds() const { return fixtures_ + "/novic-decoder/embeds.npy"; }
  std::string vocab() const { return fixtures_ + "/clip-bpe/bpe_simple_vocab_16e6.txt.gz"; }

  // Compares the command's JSON with an outputs.json run: for every embedding, the finite-score
  // beams in order (tokens exact; noun = the guide's spelling of those tokens; prob and score
  // within the fixture README's 1e-4 on log-probs), and no reported dead beams.
  void expect_matches_run(const nlohmann::json& got, const std::string& run_name,
                          const std::vector<std::string>& guide_nouns,
                          const std::vector<std::vector<int>>& guide_tokens) const {
    const nlohmann::json& ref = outputs_["runs"][run_name];
    ASSERT_TRUE(got.is_array());
    ASSERT_EQ(got.size(), ref["scores"].size());
    for (std::size_t i = 0; i < got.size(); ++i) {
      SCOPED_TRACE("embedding " + std::to_string(i));
      EXPECT_EQ(got[i]["index"].get<int>(), static_cast<int>(i));
      const nlohmann::json& results = got[i]["results"];
      std::size_t b_ref = 0, n_finite = 0;
      for (std::size_t b = 0; b < ref["scores"][i].size(); ++b) {
        if (ref["scores"][i][b].is_number()) ++n_finite;  // "-inf" is stored as a string
      }
      ASSERT_EQ(results.size(), n_finite);
      for (const auto& r : results) {
        SCOPED_TRACE("beam " + std::to_string(b_ref));
        std::vector<int> ref_tokens;
        for (int t : ref["tokens"][i][b_ref]) {
          if (t != 0) ref_tokens.push_back(t);
        }
        EXPECT_EQ(r["tokens"].get<std::vector<int>>(), ref_tokens);
        // The noun is the guide spelling of the tokens; upstream's detokenised pred spaces out
        // punctuation ("baby - walker"), so compare with spaces removed too.
        std::string want;
        for (std::size_t g = 0; g < guide_tokens.size(); ++g) {
          std::vector<int> t = guide_tokens[g];
          t.pop_back();  // end token
          if (t == ref_tokens) want = guide_nouns[g];
        }
        EXPECT_EQ(r["noun"].get<std::string>(), want);
        auto squash = [](std::string s) {
          std::erase(s, ' ');
          return s;
        };
        EXPECT_EQ(squash(r["noun"].get<std::string>()),
                  squash(ref["preds"][i][b_ref].get<std::string>()));
        const double score_ref = ref["scores"][i][b_ref].get<double>();
        const double prob_ref = ref["probs"][i][b_ref].get<double>();
        // Scores: atol 1e-4 (fixture README, float32 vs float32 upstream); probs follow as
        // relative error exp(1e-4) - 1 ~ 1e-4 (plus float32 rounding of prob itself).
        EXPECT_NEAR(r["score"].get<double>(), score_ref, 1e-4);
        EXPECT_NEAR(r["prob"].get<double>(), prob_ref, 1.5e-4 * prob_ref);
        ++b_ref;
      }
    }
  }

  std::string fixtures_, dir_;
  nlohmann::json outputs_, config_;
};

TEST_F(InferDecoderTest, PromptFreeBeam10ModePMatchesNovic) {
  const RunResult r =
      run("--model " + dir_ + "/model --embeddings " + embeds() + " --mode p --beam 10 --json");
  ASSERT_EQ(r.exit_code, 0) << r.err;
  const auto got = nlohmann::json::parse(r.out);
  expect_matches_run(got, "beam_k10_vnone_gp_t1_a0",
                     config_["vocab"]["nouns"].get<std::vector<std::string>>(),
                     config_["vocab"]["compact_tokens"].get<std::vector<std::vector<int>>>());

  // The table has the same top noun for embedding 0 in rank 1.
  const RunResult t = run("--model " + dir_ + "/model --embeddings " + embeds());
  ASSERT_EQ(t.exit_code, 0) << t.err;
  const std::string top = got[0]["results"][0]["noun"].get<std::string>();
  EXPECT_NE(t.out.find("\n0      1     " + top), std::string::npos) << t.out;
}

TEST_F(InferDecoderTest, PromptedGuide5MatchesNovicAndSkipsUnknownClasses) {
  const auto guide5 = outputs_["guide5"].get<std::vector<std::string>>();
  {
    std::ofstream f(dir_ + "/classes.txt");
    f << guide5[0] << "\n\n";
    // "dog" is a CLIP token (1929) outside this model's 195-id compact vocabulary.
    f << "dog\n";
    for (std::size_t i = 1; i < guide5.size(); ++i) f << guide5[i] << "\n";
  }
  const RunResult r = run("--model " + dir_ + "/model --embeddings " + embeds() + " --classes " +
                          dir_ + "/classes.txt --vocab " + vocab() + " --json");
  ASSERT_EQ(r.exit_code, 0) << r.err;
  EXPECT_NE(r.err.find("skipping class 'dog'"), std::string::npos) << r.err;
  // Guide tokens of the 5 classes: the model vocabulary holds all of them.
  const auto nouns = config_["vocab"]["nouns"].get<std::vector<std::string>>();
  const auto tokens = config_["vocab"]["compact_tokens"].get<std::vector<std::vector<int>>>();
  std::vector<std::vector<int>> guide_tokens;
  for (const std::string& g : guide5) {
    for (std::size_t i = 0; i < nouns.size(); ++i) {
      if (nouns[i] == g) guide_tokens.push_back(tokens[i]);
    }
  }
  ASSERT_EQ(guide_tokens.size(), guide5.size());
  expect_matches_run(nlohmann::json::parse(r.out), "beam_k10_vnone_gp_t1_a0+prompt5", guide5,
                     guide_tokens);
}

TEST_F(InferDecoderTest, BadInputExitsNonZeroNamingTheProblem) {
  const std::string model = "--model " + dir_ + "/model ";
  // Wrong embedding width: F = 32, file has 16.
  std::vector<float> bad(2 * 16, 0.25f);
  const std::int64_t shape[2] = {2, 16};
  ASSERT_TRUE(runtime::write_npy_f32(dir_ + "/bad.npy", shape, bad.data()));
  RunResult r = run(model + "--embeddings " + dir_ + "/bad.npy");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("bad.npy"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("embed_dim"), std::string::npos) << r.err;
  EXPECT_TRUE(r.out.find("{") == std::string::npos);

  r = run(model + "--embeddings " + dir_ + "/missing.npy");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("missing.npy"), std::string::npos) << r.err;

  r = run(model + "--embeddings " + embeds() + " --mode q");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("--mode"), std::string::npos) << r.err;

  {
    std::ofstream f(dir_ + "/empty.txt");
    f << "\n  \nzebra\n";  // blank lines and an unknown class only
  }
  r = run(model + "--embeddings " + embeds() + " --classes " + dir_ + "/empty.txt --vocab " +
          vocab());
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("empty.txt: no usable class names"), std::string::npos) << r.err;
}

}  // namespace
}  // namespace anomnovic
