// tools/convert_novic_checkpoint.py end to end on the NOVIC-format checkpoint of
// shared/fixtures/novic-decoder (ovod_*/ovod_chunk*.model, a torch.save of what NOVIC's train.py
// writes, loaded back by an unmodified NOVICModel to make the fixture's outputs):
// (a) the converted directory holds every tensor of the fixture's decoder.safetensors byte for
//     byte and the same sizes, target config and vocabulary (nouns and compact token sequences,
//     tokenized here by the converter) as the fixture's config.json;
// (b) NovicDecoder::load on it reproduces every greedy / beam run of outputs.json (the same
//     checks as test_novic_decoder, novic_golden.hpp);
// (c) corrupted checkpoints (written by the same python in the test) fail with exit code 1, a
//     message naming the key, and nothing written.
// Needs a python3 that imports torch (found at configure time); skips otherwise.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/runtime/novic_decoder.hpp"
#include "novic_checkpoint.hpp"
#include "novic_golden.hpp"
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
const std::string kBpe = std::string(ANOMNOVIC_CLIP_BPE_DIR) + "/bpe_simple_vocab_16e6.txt.gz";

RunResult run_python(const std::string& args) {
  return testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " " + args);
}

class NovicConvertTest : public ::testing::Test {
 protected:
  void SetUp() override {
    if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0) {
      GTEST_SKIP() << "no python3 with torch found at configure time (apt-get install "
                      "python3-torch, then re-run cmake)";
    }
    ckpt_ = fixture_checkpoint(kFixture);
    if (ckpt_.empty() || !fs::exists(kBpe)) {
      GTEST_SKIP() << "fixtures missing: " << kFixture << "/ovod_*/*.model or " << kBpe
                   << " (shared/fixtures next to the repo)";
    }
    dir_ = (fs::temp_directory_path() / ("anomnovic_novic_convert_" + std::to_string(getpid())))
               .string();
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  RunResult convert(const std::string& ckpt, const std::string& out,
                    const std::string& extra = "") {
    return run_python(quote(ANOMNOVIC_CONVERTER_PATH) + " " + quote(ckpt) + " --out " + quote(out) +
                      " --tokenizer-vocab " + quote(kBpe) + extra);
  }
  // No leftovers of a failed conversion in dir_ besides the given entries.
  void expect_nothing_written(const std::vector<std::string>& allowed) {
    for (const auto& e : fs::directory_iterator(dir_)) {
      const std::string name = e.path().filename().string();
      if (std::find(allowed.begin(), allowed.end(), name) == allowed.end()) {
        ADD_FAILURE() << "left behind: " << name;
      }
    }
  }
  std::string ckpt_, dir_;
};

TEST_F(NovicConvertTest, TensorsAndConfigEqualTheFixtureDirectory) {
  const std::string out = dir_ + "/model";
  const RunResult r = convert(ckpt_, out);
  ASSERT_EQ(r.exit_code, 0) << r.output;

  auto want = runtime::SafeTensors::open(kFixture + "/decoder.safetensors");
  auto got = runtime::SafeTensors::open(out + "/model.safetensors");
  ASSERT_TRUE(want) << want.error().message;
  ASSERT_TRUE(got) << got.error().message;
  ASSERT_EQ(got->tensors().size(), want->tensors().size());
  for (const auto& w : want->tensors()) {
    SCOPED_TRACE(w.name);
    const runtime::TensorInfo* g = got->find(w.name);
    ASSERT_NE(g, nullptr) << "missing in the converted directory";
    EXPECT_EQ(g->dtype, w.dtype);
    EXPECT_EQ(g->shape, w.shape);
    const auto gb = got->bytes(*g), wb = want->bytes(w);
    ASSERT_EQ(gb.size(), wb.size());
    EXPECT_EQ(std::memcmp(gb.data(), wb.data(), wb.size()), 0) << "tensor bytes differ";
  }

  // The runtime's view of both configs: every size, the noun list, the token sequences.
  auto wc = runtime::parse_novic_decoder_config(kFixture + "/config.json");
  auto gc = runtime::parse_novic_decoder_config(out + "/config.json");
  ASSERT_TRUE(wc) << wc.error().message;
  ASSERT_TRUE(gc) << gc.error().message;
  EXPECT_EQ(gc->embed_dim, wc->embed_dim);
  EXPECT_EQ(gc->hidden_dim, wc->hidden_dim);
  EXPECT_EQ(gc->num_heads, wc->num_heads);
  EXPECT_EQ(gc->num_layers, wc->num_layers);
  EXPECT_EQ(gc->feedfwd_dim, wc->feedfwd_dim);
  EXPECT_EQ(gc->prefix_len, wc->prefix_len);
  EXPECT_EQ(gc->vocab_size, wc->vocab_size);
  EXPECT_EQ(gc->token_length, wc->token_length);
  EXPECT_EQ(gc->layer_norm_eps, wc->layer_norm_eps);
  auto wv = runtime::parse_novic_vocab(kFixture + "/config.json", *wc);
  auto gv = runtime::parse_novic_vocab(out + "/config.json", *gc);
  ASSERT_TRUE(wv) << wv.error().message;
  ASSERT_TRUE(gv) << gv.error().message;
  EXPECT_EQ(gv->nouns, wv->nouns);
  EXPECT_EQ(gv->tokens, wv->tokens);

  // Every field of the fixture's model / target_config / vocab sections, as JSON (the
  // fixture's model.perturbation describes how its random weights were made: not a model field).
  const nlohmann::json wj = read_json(kFixture + "/config.json");
  const nlohmann::json gj = read_json(out + "/config.json");
  for (const char* section : {"model", "target_config", "vocab"}) {
    ASSERT_TRUE(gj.contains(section)) << section;
    for (const auto& [key, value] : wj[section].items()) {
      if (std::string(section) == "model" && key == "perturbation") continue;
      ASSERT_TRUE(gj[section].contains(key)) << section << "." << key;
      EXPECT_EQ(gj[section][key], value) << section << "." << key;
    }
  }
  EXPECT_TRUE(fs::exists(out + "/bpe_simple_vocab_16e6.txt.gz"));
  EXPECT_EQ(fs::file_size(out + "/bpe_simple_vocab_16e6.txt.gz"), fs::file_size(kBpe));
}

TEST_F(NovicConvertTest, LoadedDirectoryReproducesUpstreamGeneration) {
  const std::string out = dir_ + "/model";
  const RunResult r = convert(ckpt_, out);
  ASSERT_EQ(r.exit_code, 0) << r.output;
  novic_golden::Fixture f =
      novic_golden::load_fixture(out + "/config.json", out + "/model.safetensors", kFixture);
  ASSERT_TRUE(f.st);
  auto pool = novic_golden::make_pool(2);
  // Through the directory loader (config.json + model.safetensors), as `anomnovic infer decoder`.
  auto dec = runtime::NovicDecoder::load(out, *pool,
                                         {.isa = kernels::best_isa(),
                                          .max_crops = static_cast<int>(f.embeds.shape[0]),
                                          .max_beams = novic_golden::max_run_k(f)});
  ASSERT_TRUE(dec) << dec.error().message;
  const auto checked = novic_golden::check_all_runs(f, **dec);
  std::string list;
  for (const auto& name : checked) list += " " + name;
  std::printf("converted directory: checked %zu runs:%s\n", checked.size(), list.c_str());
  EXPECT_GE(checked.size(), 6u);  // greedy and beam, modes n/p/r, at least
}

// Writes corrupted copies of the checkpoint with the python that runs the converter: each
// variant is the fixture checkpoint (a trusted file, loaded with weights_only=False) with one
// change.
constexpr const char* kCorrupt = R"PY(
import collections, sys, torch
src, out = sys.argv[1], sys.argv[2]
def load():
    return torch.load(src, map_location='cpu', weights_only=False)
c = load(); del c['model_state_dict']['transformer.layers.1.linear1.weight']
torch.save(c, out + '/missing_tensor.model')
c = load(); c['target_config']['vocab_size'] += 1
torch.save(c, out + '/vocab_size.model')
c = load(); V = c['target_config']['vocab_size']
c['target_config']['vocab_size'] = V + 1
c['target_config']['compact_unmap'] = torch.cat([c['target_config']['compact_unmap'], torch.tensor([49406])])
c['target_config']['compact_map'][49406] = V
torch.save(c, out + '/vocab_rows.model')
c = load(); del c['target_config']
torch.save(c, out + '/missing_target_config.model')
c = load(); del c['cfg_flat']['num_heads']
torch.save(c, out + '/missing_cfg_key.model')
c = load(); c['cfg_flat']['frobnicate_factor'] = 3
torch.save(c, out + '/unknown_cfg_key.model')
c = load(); c['cfg_flat']['layer_activation'] = 'relu'
torch.save(c, out + '/relu.model')
c = load(); c['model_state_dict']['embed_mlp.mlp.0.bias'] = torch.zeros(4)
torch.save(c, out + '/extra_tensor.model')
c = load(); c['model_state_dict']['causality_mask'][0, 5] = 0.0
torch.save(c, out + '/mask.model')
c = load(); c['ema_state_dict'] = {}
torch.save(c, out + '/unknown_top.model')
c = load(); c['data_config']['use_weights'] = collections.Counter()
torch.save(c, out + '/unsafe_global.model')
torch.save([1, 2, 3], out + '/list.model')
open(out + '/text.model', 'w').write('not a checkpoint\n')
)PY";

TEST_F(NovicConvertTest, CorruptedCheckpointsFailNamingTheKey) {
  {
    std::ofstream py(dir_ + "/corrupt.py");
    py << kCorrupt;
  }
  const RunResult w =
      run_python(quote(dir_ + "/corrupt.py") + " " + quote(ckpt_) + " " + quote(dir_));
  ASSERT_EQ(w.exit_code, 0) << w.output;
  struct Case {
    std::string file;
    std::vector<std::string> expect;  // substrings of the message
  };
  const std::vector<Case> cases = {
      {"missing_tensor", {"missing tensor", "transformer.layers.1.linear1.weight"}},
      {"vocab_size", {"target_config.vocab_size", "compact_unmap"}},
      {"vocab_rows", {"target_config.vocab_size", "logits_linear.weight"}},
      {"missing_target_config", {"missing top-level key 'target_config'"}},
      {"missing_cfg_key", {"cfg_flat", "num_heads"}},
      {"unknown_cfg_key", {"frobnicate_factor", "--ignore-cfg-key"}},
      {"relu", {"cfg_flat.layer_activation", "relu"}},
      {"extra_tensor", {"unknown tensors", "embed_mlp.mlp.0.bias"}},
      {"mask", {"causality_mask"}},
      {"unknown_top", {"unknown top-level keys", "ema_state_dict"}},
      {"unsafe_global", {"collections.Counter", "--trust-pickle"}},
      {"list", {"expected a dict"}},
      {"text", {"cannot load as a torch checkpoint"}},
  };
  std::vector<std::string> inputs = {"corrupt.py"};
  for (const auto& c : cases) inputs.push_back(c.file + ".model");
  for (const auto& c : cases) {
    SCOPED_TRACE(c.file);
    const RunResult r = convert(dir_ + "/" + c.file + ".model", dir_ + "/out");
    EXPECT_EQ(r.exit_code, 1) << r.output;
    for (const auto& s : c.expect) EXPECT_NE(r.output.find(s), std::string::npos) << r.output;
    EXPECT_EQ(r.output.find("Traceback"), std::string::npos) << r.output;
    EXPECT_FALSE(fs::exists(dir_ + "/out"));
    expect_nothing_written(inputs);
  }
  // An unknown cfg_flat key the user declares irrelevant converts (and is recorded).
  const RunResult ok = convert(dir_ + "/unknown_cfg_key.model", dir_ + "/out",
                               " --ignore-cfg-key frobnicate_factor");
  ASSERT_EQ(ok.exit_code, 0) << ok.output;
  const nlohmann::json j = read_json(dir_ + "/out/config.json");
  EXPECT_EQ(j["source"]["ignored_cfg_keys"], nlohmann::json::array({"frobnicate_factor"}));
  // A tokenizer file that is not the BPE merges file: refused before anything is written.
  fs::remove_all(dir_ + "/out");
  const RunResult bad_tok =
      run_python(quote(ANOMNOVIC_CONVERTER_PATH) + " " + quote(ckpt_) + " --out " +
                 quote(dir_ + "/out") + " --tokenizer-vocab " + quote(dir_ + "/corrupt.py"));
  EXPECT_EQ(bad_tok.exit_code, 1) << bad_tok.output;
  EXPECT_NE(bad_tok.output.find("--tokenizer-vocab"), std::string::npos) << bad_tok.output;
  EXPECT_FALSE(fs::exists(dir_ + "/out"));
}

// --tower-dir: the converted directory gains tower/ (a byte copy) and is a full classifier that
// Classifier::configure loads and runs; a tower of another embed_dim or without its files is an
// error naming the file, and nothing is written.
TEST_F(NovicConvertTest, TowerDirMakesAFullClassifier) {
  const std::string tower = dir_ + "/tower32";
  ASSERT_TRUE(testing::write_random_tower(tower, 32, 4));
  const std::string out = dir_ + "/classifier";
  RunResult r = convert(ckpt_, out, " --tower-dir " + quote(tower));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  for (const char* f : {"/config.json", "/visual.safetensors"}) {
    std::ifstream a(tower + f, std::ios::binary), b(out + "/tower" + f, std::ios::binary);
    const std::string sa((std::istreambuf_iterator<char>(a)), {});
    const std::string sb((std::istreambuf_iterator<char>(b)), {});
    EXPECT_FALSE(sa.empty());
    EXPECT_EQ(sa, sb) << f;
  }
  EXPECT_EQ(read_json(out + "/config.json").at("files").at("tower"), "tower");
  runtime::WorkerPoolConfig pc;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  component::ClassifierOptions o;
  o.pool = pool->get();
  o.max_crops = 2;
  o.max_frame_width = 64;
  o.max_frame_height = 64;
  auto c = component::Classifier::configure(out, o);
  ASSERT_TRUE(c) << c.error().message;
  std::vector<std::uint8_t> px(64 * 48 * 3);
  for (std::size_t i = 0; i < px.size(); ++i) px[i] = static_cast<std::uint8_t>(i * 37 % 251);
  const component::Box boxes[2] = {{4, 4, 20, 20, 1.0f}, {30, 10, 30, 30, 0.5f}};
  component::CropClass res[2];
  ASSERT_EQ(
      (*c)->classify({64, 48, component::PixelFormat::kRgb8, 64 * 3, px.data()}, boxes, 2, res), 2);
  for (const auto& x : res) {
    ASSERT_EQ(x.count, 1);
    EXPECT_EQ((*c)->target_names().at(static_cast<std::size_t>(x.best().index)), x.best().noun);
  }

  // Errors: embed_dim mismatch, missing files, not a directory.
  const std::string wide = dir_ + "/tower48";
  ASSERT_TRUE(testing::write_random_tower(wide, 48, 4));
  const std::string bad_out = dir_ + "/bad";
  r = convert(ckpt_, bad_out, " --tower-dir " + quote(wide));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find(wide + "/config.json: embed_dim 48"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("embed_dim 32"), std::string::npos) << r.output;
  fs::remove(wide + "/visual.safetensors");
  r = convert(ckpt_, bad_out, " --tower-dir " + quote(wide));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("missing visual.safetensors"), std::string::npos) << r.output;
  r = convert(ckpt_, bad_out, " --tower-dir " + quote(dir_ + "/nothere"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find(dir_ + "/nothere: not a directory"), std::string::npos) << r.output;
  expect_nothing_written({"tower32", "tower48", "classifier"});
}

}  // namespace
}  // namespace anomnovic
