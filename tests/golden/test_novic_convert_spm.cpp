// SigLIP (NOVIC ta4-style) checkpoints: tools/convert_novic_checkpoint.py --tokenizer-spm and the
// SentencePiece class-list tokenizer (runtime::SpmTokenizer via component::ClassTokenizer).
// The released ta4 files cannot be fetched here, so tests/support/make_spm_checkpoint.py builds
// one of the same structure from the shared novic-decoder fixture: a SentencePiece model trained
// with python3-sentencepiece (T5/SigLIP ids) and a NOVIC checkpoint whose target config is built
// as NOVIC's create_target_config does for such a tokenizer. Checked here:
// (a) the converted directory: tokenizer entry, spiece.model copy, the nouns and their compact
//     sequences equal to what python's SentencePiece gives;
// (b) the C++ tokenizer (open_clip canonicalize clean + libsentencepiece) gives the same ids as
//     python for every noun and for case / punctuation / underscore / HTML-entity variants;
// (c) `anomnovic infer decoder` prompted with the model's own noun list gives exactly the
//     prompt-free results (same trie from two tokenizations);
// (d) errors: the wrong tokenizer option for the embedder, a SentencePiece model of another
//     vocabulary size, a file that is no SentencePiece model, an unknown tokenizer type, a class
//     name with a piece outside the model's vocabulary (reported and skipped, as NOVIC does).
// Needs a python3 that imports torch (found at configure time); skips otherwise.
#include <dlfcn.h>
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/runtime/bpe_tokenizer.hpp"
#include "novic_checkpoint.hpp"
#include "run_command.hpp"
#include "tiny_classifier.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

using testing::fixture_checkpoint;
using testing::quote;
using testing::read_json;
using testing::RunResult;

const std::string kFixture = ANOMNOVIC_NOVIC_FIXTURE_DIR;

std::string slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), {}};
}

class NovicConvertSpmTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0 || fixture_checkpoint(kFixture).empty()) return;
    dir_ = (fs::temp_directory_path() / ("anomnovic_spm_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    made_ =
        testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " " + quote(ANOMNOVIC_MAKE_SPM) +
                             " " + quote(fixture_checkpoint(kFixture)) + " " + quote(dir_ + "/in"));
    if (made_.exit_code == 0) {
      converted_ = convert(dir_ + "/in/spm.model", dir_ + "/model",
                           " --tokenizer-spm " + quote(dir_ + "/in/spiece.model"));
    }
  }
  static void TearDownTestSuite() {
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  void SetUp() override {
    if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0) {
      GTEST_SKIP() << "no python3 with torch found at configure time (apt-get install "
                      "python3-torch python3-sentencepiece, then re-run cmake)";
    }
    if (fixture_checkpoint(kFixture).empty()) GTEST_SKIP() << "fixture missing: " << kFixture;
    ASSERT_EQ(made_.exit_code, 0) << made_.output;
    ASSERT_EQ(converted_.exit_code, 0) << converted_.output;
    expected_ = read_json(dir_ + "/in/expected.json");
  }
  static RunResult convert(const std::string& ckpt, const std::string& out,
                           const std::string& tokenizer) {
    return testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " " +
                                quote(ANOMNOVIC_CONVERTER_PATH) + " " + quote(ckpt) + " --out " +
                                quote(out) + tokenizer);
  }
  // `anomnovic infer decoder ARGS --json`: exit code, stdout, stderr.
  struct Cli {
    int exit_code;
    std::string out, err;
  };
  static Cli infer_decoder(const std::string& args) {
    const std::string out = dir_ + "/stdout.txt", err = dir_ + "/stderr.txt";
    const std::string cmd =
        std::string(ANOMNOVIC_CLI_PATH) + " infer decoder " + args + " >" + out + " 2>" + err;
    const int status = std::system(cmd.c_str());
    return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, slurp(out), slurp(err)};
  }
  static std::string model() { return dir_ + "/model"; }

  static inline std::string dir_;
  static inline RunResult made_{-1, ""}, converted_{-1, ""};
  nlohmann::json expected_;
};

// First in this file, so that it is this process's first SentencePiece use: with the system
// libprotobuf already in the global scope (as libtorch brings it into anomnovic-train and
// anomnovic-bench), the module still loads and encodes. libsentencepiece linked directly into
// such a process crashes in libprotobuf's static initialisers (spm_module.cpp).
TEST_F(NovicConvertSpmTest, LoadsNextToTheSystemLibprotobuf) {
  void* pb = nullptr;
  for (const char* name : {"libprotobuf.so.32", "libprotobuf.so"}) {
    if ((pb = dlopen(name, RTLD_NOW | RTLD_GLOBAL)) != nullptr) break;
  }
  if (pb == nullptr) GTEST_SKIP() << "no system libprotobuf to load (libtorch-dev brings it)";
  auto tok = component::ClassTokenizer::for_model(model());
  ASSERT_TRUE(tok) << tok.error().message;
  const auto& nouns = expected_.at("nouns");
  for (std::size_t i = 0; i < nouns.size(); ++i) {
    auto ids = tok->encode(nouns[i].get<std::string>());
    ASSERT_TRUE(ids) << ids.error().message;
    EXPECT_EQ(*ids, expected_.at("ids")[i].get<std::vector<int>>());
  }
}

TEST_F(NovicConvertSpmTest, DirectoryHasTheSentencePieceTokenizerAndPythonsSequences) {
  const nlohmann::json c = read_json(model() + "/config.json");
  EXPECT_EQ(c.at("tokenizer").at("type"), "sentencepiece");
  EXPECT_EQ(c.at("tokenizer").at("file"), "spiece.model");
  EXPECT_EQ(c.at("tokenizer").at("clean"), "canonicalize");
  EXPECT_EQ(c.at("files").at("tokenizer_spm"), "spiece.model");
  EXPECT_FALSE(c.at("files").contains("tokenizer_vocab"));
  EXPECT_EQ(slurp(model() + "/spiece.model"), slurp(dir_ + "/in/spiece.model"));
  EXPECT_FALSE(fs::exists(model() + "/bpe_simple_vocab_16e6.txt.gz"));
  EXPECT_EQ(c.at("source").at("embedder_spec"), "openclip:timm/ViT-B-16-SigLIP");
  EXPECT_EQ(c.at("vocab").at("nouns"), expected_.at("nouns"));
  EXPECT_EQ(c.at("vocab").at("token_ids"), expected_.at("ids"));
  EXPECT_EQ(c.at("vocab").at("compact_tokens"), expected_.at("compact"));
  // Compact id 0 is the pad id (0), and the separate eos id (1) maps to it as well.
  EXPECT_EQ(c.at("target_config").at("compact_unmap").at(0), expected_.at("pad_id"));
  EXPECT_FALSE(c.at("target_config").at("compact_map_nonneg").contains("2"));  // unk unused
  EXPECT_EQ(c.at("target_config").at("compact_map_nonneg").at("1"), 0);
  EXPECT_GT(expected_.at("nouns").size(), 50u);
}

TEST_F(NovicConvertSpmTest, CxxTokenizerMatchesPythonSentencePiece) {
  auto tok = component::ClassTokenizer::for_model(model());
  ASSERT_TRUE(tok) << tok.error().message;
  EXPECT_EQ(tok->description(), "SentencePiece " + model() + "/spiece.model");
  auto map = component::read_compact_map(
      model() + "/config.json",
      read_json(model() + "/config.json").at("target_config").at("vocab_size").get<int>());
  ASSERT_TRUE(map) << map.error().message;
  const auto& nouns = expected_.at("nouns");
  for (std::size_t i = 0; i < nouns.size(); ++i) {
    const std::string noun = nouns[i].get<std::string>();
    auto ids = tok->encode(noun);
    ASSERT_TRUE(ids) << ids.error().message;
    EXPECT_EQ(*ids, expected_.at("ids")[i].get<std::vector<int>>()) << noun;
    std::vector<int> seq;
    for (int id : *ids) seq.push_back(map->at(id));
    seq.push_back(0);
    EXPECT_EQ(seq, expected_.at("compact")[i].get<std::vector<int>>()) << noun;
  }
  const auto& variants = expected_.at("variants");
  ASSERT_GE(variants.size(), 10u);
  for (std::size_t i = 0; i < variants.size(); ++i) {
    const std::string v = variants[i].get<std::string>();
    EXPECT_EQ(runtime::BpeTokenizer::clean_canonicalize(v),
              expected_.at("variant_clean")[i].get<std::string>())
        << v;
    auto ids = tok->encode(v);
    ASSERT_TRUE(ids) << ids.error().message;
    EXPECT_EQ(*ids, expected_.at("variant_ids")[i].get<std::vector<int>>()) << v;
  }
  EXPECT_EQ(tok->token_string(1), "</s>");
}

TEST_F(NovicConvertSpmTest, PromptedWithTheOwnNounListEqualsPromptFree) {
  std::ofstream(dir_ + "/classes.txt") << [&] {
    std::string s;
    for (const auto& n : expected_.at("nouns")) s += n.get<std::string>() + "\n";
    return s;
  }();
  const std::string common = "--model " + quote(model()) + " --embeddings " +
                             quote(kFixture + "/embeds.npy") + " --beam 5 --json";
  const Cli free = infer_decoder(common);
  ASSERT_EQ(free.exit_code, 0) << free.err;
  const Cli prompted = infer_decoder(common + " --classes " + quote(dir_ + "/classes.txt"));
  ASSERT_EQ(prompted.exit_code, 0) << prompted.err;
  EXPECT_EQ(prompted.err.find("skipping"), std::string::npos) << prompted.err;
  const nlohmann::json a = nlohmann::json::parse(free.out), b = nlohmann::json::parse(prompted.out);
  ASSERT_TRUE(a.is_array());
  ASSERT_GT(a.size(), 0u);
  EXPECT_EQ(a, b);
  for (const auto& e : a) {
    ASSERT_FALSE(e.at("results").empty());
    const std::string noun = e.at("results")[0].at("noun").get<std::string>();
    EXPECT_NE(std::find(expected_.at("nouns").begin(), expected_.at("nouns").end(), noun),
              expected_.at("nouns").end())
        << noun;
  }
}

// The Classifier stage (detect --classifier --classes, the DDS node) takes the same tokenizer: a
// converted SigLIP-style decoder plus a tower configures in prompted mode, and a class with a
// piece outside the vocabulary is a configure error naming the file and line.
TEST_F(NovicConvertSpmTest, ClassifierPromptedModeUsesSentencePiece) {
  const std::string dir = dir_ + "/classifier";
  fs::remove_all(dir);
  fs::copy(model(), dir, fs::copy_options::recursive);
  ASSERT_TRUE(testing::write_random_tower(dir + "/tower", 32, 4));
  runtime::WorkerPoolConfig pc;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  component::ClassifierOptions o;
  o.pool = pool->get();
  o.max_crops = 2;
  o.max_frame_width = 64;
  o.max_frame_height = 64;
  const auto& nouns = expected_.at("nouns");
  o.classes = component::ClassList{
      "classes.txt", {nouns[3].get<std::string>(), nouns[7].get<std::string>()}, {1, 2}};
  auto c = component::Classifier::configure(dir, o);
  ASSERT_TRUE(c) << c.error().message;
  std::vector<std::uint8_t> px(64 * 48 * 3);
  for (std::size_t i = 0; i < px.size(); ++i) px[i] = static_cast<std::uint8_t>(i * 37 % 251);
  const component::Box boxes[1] = {{4, 4, 30, 30, 1.0f}};
  component::CropClass res[1];
  ASSERT_EQ(
      (*c)->classify({64, 48, component::PixelFormat::kRgb8, 64 * 3, px.data()}, boxes, 1, res), 1);
  ASSERT_GE(res[0].count, 1);
  const std::string best = res[0].best().noun;
  EXPECT_TRUE(best == nouns[3].get<std::string>() || best == nouns[7].get<std::string>()) << best;

  o.classes = component::ClassList{"classes.txt", {"\xce\xa9mega"}, {4}};
  c = component::Classifier::configure(dir, o);
  ASSERT_FALSE(c);
  EXPECT_NE(c.error().message.find("classes.txt:4: class '\xce\xa9mega': token "),
            std::string::npos)
      << c.error().message;
  EXPECT_NE(c.error().message.find("is not in the model vocabulary"), std::string::npos)
      << c.error().message;
}

TEST_F(NovicConvertSpmTest, ErrorsNameTheProblem) {
  const std::string ckpt = dir_ + "/in/spm.model";
  // The BPE option for a SigLIP checkpoint.
  RunResult r = convert(
      ckpt, dir_ + "/bad1",
      " --tokenizer-vocab " + quote(kFixture + "/../clip-bpe/bpe_simple_vocab_16e6.txt.gz"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("'openclip:timm/ViT-B-16-SigLIP'"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("pass --tokenizer-spm"), std::string::npos) << r.output;
  // A SentencePiece model of another size.
  const std::string other = dir_ + "/in/spiece_other.model";
  r = convert(ckpt, dir_ + "/bad2", " --tokenizer-spm " + quote(other));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("target_config.compact_map: " +
                          std::to_string(expected_.at("vocab_size").get<int>()) +
                          " entries but the tokenizer (--tokenizer-spm " + other + ")"),
            std::string::npos)
      << r.output;
  // Not a SentencePiece model.
  const std::string junk = dir_ + "/junk.model";
  std::ofstream(junk) << "not a model\n";
  r = convert(ckpt, dir_ + "/bad3", " --tokenizer-spm " + quote(junk));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--tokenizer-spm " + junk + ": not a SentencePiece model"),
            std::string::npos)
      << r.output;
  // The SentencePiece option for a CLIP-BPE checkpoint.
  r = convert(fixture_checkpoint(kFixture), dir_ + "/bad4",
              " --tokenizer-spm " + quote(dir_ + "/in/spiece.model"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("pass --tokenizer-vocab, not --tokenizer-spm"), std::string::npos)
      << r.output;
  for (const char* d : {"/bad1", "/bad2", "/bad3", "/bad4"}) EXPECT_FALSE(fs::exists(dir_ + d));

  // The runtime side: a broken spiece.model, an unknown tokenizer type.
  const std::string broken = dir_ + "/broken";
  fs::copy(model(), broken, fs::copy_options::recursive);
  std::ofstream(broken + "/spiece.model", std::ios::trunc) << "garbage";
  auto tok = component::ClassTokenizer::for_model(broken);
  ASSERT_FALSE(tok);
  EXPECT_NE(tok.error().message.find(broken + "/spiece.model: not a SentencePiece model file"),
            std::string::npos)
      << tok.error().message;
  nlohmann::json c = read_json(broken + "/config.json");
  c["tokenizer"]["type"] = "wordpiece";
  std::ofstream(broken + "/config.json", std::ios::trunc) << c.dump();
  tok = component::ClassTokenizer::for_model(broken);
  ASSERT_FALSE(tok);
  EXPECT_NE(tok.error().message.find(broken +
                                     "/config.json: tokenizer.type: 'wordpiece' is not supported"),
            std::string::npos)
      << tok.error().message;

  // A class whose piece the model never saw is reported and skipped; the rest still run.
  std::ofstream(dir_ + "/classes2.txt") << "\xce\xa9mega\n"
                                        << expected_.at("nouns")[0].get<std::string>() << "\n";
  const Cli cli = infer_decoder("--model " + quote(model()) + " --embeddings " +
                                quote(kFixture + "/embeds.npy") + " --classes " +
                                quote(dir_ + "/classes2.txt") + " --json");
  EXPECT_EQ(cli.exit_code, 0) << cli.err;
  EXPECT_NE(cli.err.find(dir_ + "/classes2.txt:1: skipping class '\xce\xa9mega': token "),
            std::string::npos)
      << cli.err;
  EXPECT_NE(cli.err.find("is not in the model vocabulary"), std::string::npos) << cli.err;
}

}  // namespace
}  // namespace anomnovic
