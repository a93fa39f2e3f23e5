// Tests of the demo classifier's training side (issue 5 item 5): the libtorch NOVIC decoder
// (training/torch_novic) against the runtime NovicDecoder after export (teacher-forced logits,
// greedy and beam results), the learned BPE in the runtime tokenizer, a resumable smoke run of
// `train_classifier` on a synthetic object pool whose loss falls and whose classifier directory
// loads in component::Classifier, and (label model) the shipped models/demo-classifier-s.
#include <gtest/gtest.h>
#include <torch/torch.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <set>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/runtime/bpe_tokenizer.hpp"
#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/worker_pool.hpp"
#include "anomnovic/training/classifier_train.hpp"
#include "anomnovic/training/torch_novic.hpp"

namespace anomnovic::training {
namespace {

namespace fs = std::filesystem;

fs::path temp_dir(const std::string& name) {
  fs::path p =
      fs::temp_directory_path() / ("anomnovic_cls_" + name + "_" + std::to_string(getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

std::unique_ptr<runtime::WorkerPool> make_pool() {
  runtime::WorkerPoolConfig c;
  c.threads = 1;
  auto p = runtime::WorkerPool::create(c);
  EXPECT_TRUE(p);
  return std::move(p.value());
}

TEST(TorchNovic, ExportMatchesRuntimeLogitsGreedyAndBeams) {
  runtime::NovicDecoderConfig c;
  c.embed_dim = 24, c.hidden_dim = 32, c.num_heads = 2, c.num_layers = 2, c.feedfwd_dim = 48;
  c.prefix_len = 3, c.vocab_size = 17, c.token_length = 5;
  NovicWeights w = random_novic_weights(c, 5);
  {  // larger tied embedding and positions than the training init, so argmaxes are not ties
    torch::NoGradGuard ng;
    w["logits_linear.weight"].mul_(40.0);
    w["pos_embedding.embedding.weight"].mul_(20.0);
  }
  runtime::NovicVocab v;
  std::mt19937_64 rng(3);
  std::set<std::vector<int>> seen;
  while (v.nouns.size() < 12) {
    std::vector<int> t;
    // < Cmax tokens incl. the end (NOVIC generation runs Cmax - 1 steps)
    const int len = 1 + static_cast<int>(rng() % (c.token_length - 2));
    for (int i = 0; i < len; ++i) t.push_back(1 + static_cast<int>(rng() % (c.vocab_size - 1)));
    t.push_back(0);
    if (!seen.insert(t).second) continue;
    v.nouns.push_back("noun" + std::to_string(v.nouns.size()));
    v.tokens.push_back(t);
  }
  std::vector<int> unmap(c.vocab_size);
  for (int i = 0; i < c.vocab_size; ++i) unmap[i] = 1000 + i;
  const fs::path dir = temp_dir("novic_export");
  ASSERT_TRUE(export_novic_decoder(c, w, v, unmap, {{"note", "test"}}, dir.string()));
  auto pool = make_pool();
  runtime::NovicDecoderOptions o;
  o.max_crops = 1, o.max_beams = 6;
  auto dec = runtime::NovicDecoder::load(dir.string(), *pool, o);
  ASSERT_TRUE(dec) << dec.error().message;
  auto cfg2 = runtime::parse_novic_decoder_config((dir / "config.json").string());
  ASSERT_TRUE(cfg2);
  EXPECT_EQ(cfg2->vocab_size, c.vocab_size);
  auto voc2 = runtime::parse_novic_vocab((dir / "config.json").string(), *cfg2);
  ASSERT_TRUE(voc2) << voc2.error().message;
  EXPECT_EQ(voc2->tokens, v.tokens);
  auto trie = runtime::TokenTrie::build(v.tokens, c.vocab_size, c.token_length);
  ASSERT_TRUE(trie);
  runtime::NovicBeams out = (*dec)->make_output();
  torch::NoGradGuard ng;
  auto gen = at::detail::createCPUGenerator(9);
  int greedy_checked = 0;
  for (int e = 0; e < 6; ++e) {
    const torch::Tensor emb = torch::randn({c.embed_dim}, gen);
    const float* ep = emb.data_ptr<float>();
    // Teacher-forced logits of every noun.
    for (const auto& t : v.tokens) {
      const int n = static_cast<int>(t.size()) - 1;
      std::vector<int64_t> in(t.begin(), t.end() - 1);
      const torch::Tensor ref = torch_novic_logits(c, w, emb.view({1, -1}),
                                                   torch::tensor(in, torch::kLong).view({1, n}))[0];
      std::vector<float> got(static_cast<std::size_t>(n + 1) * c.vocab_size);
      (*dec)->forward_full(ep, t.data(), n, got.data());
      const torch::Tensor g = torch::from_blob(got.data(), {n + 1, c.vocab_size});
      const double rel = ((g - ref).norm() / ref.norm()).item<double>();
      EXPECT_LT(rel, 1e-5) << "embedding " << e << " noun tokens " << n;
    }
    // Greedy: runtime (k = 1, mode p) == libtorch greedy over the same trie.
    const GreedyResult ref = torch_novic_greedy(c, w, emb, *trie);
    ASSERT_TRUE(
        (*dec)->generate(ep, 1, {.k = 1, .guide = runtime::GuideMode::kPlain}, &*trie, &out));
    ASSERT_GE(ref.target, 0);
    EXPECT_EQ(out.targets[0], ref.target);
    std::vector<int> got(out.seq(0, 0), out.seq(0, 0) + out.lengths[0]);
    EXPECT_EQ(got, ref.tokens);
    EXPECT_NEAR(out.scores[0], ref.score, 1e-3);
    ++greedy_checked;
    // Beams: every finite beam's score is libtorch's teacher-forced log-prob of its sequence,
    // and the best beam is at least as good as greedy.
    ASSERT_TRUE(
        (*dec)->generate(ep, 1, {.k = 6, .guide = runtime::GuideMode::kPlain}, &*trie, &out));
    EXPECT_GE(out.scores[0], ref.score - 1e-3);
    for (int b = 0; b < 6; ++b) {
      if (!std::isfinite(out.scores[b])) continue;
      const int len = out.lengths[b];
      std::vector<int64_t> in(out.seq(0, b), out.seq(0, b) + len - 1);
      const torch::Tensor lp = torch::log_softmax(
          torch_novic_logits(c, w, emb.view({1, -1}),
                             torch::tensor(in, torch::kLong).view({1, len - 1}))[0],
          -1);
      double s = 0;
      for (int i = 0; i < len; ++i) s += lp[i][out.seq(0, b)[i]].item<double>();
      EXPECT_NEAR(out.scores[b], s, 1e-3) << "beam " << b;
      ASSERT_GE(out.targets[b], 0);
      EXPECT_EQ(v.tokens[out.targets[b]], std::vector<int>(out.seq(0, b), out.seq(0, b) + len));
    }
  }
  EXPECT_EQ(greedy_checked, 6);
  fs::remove_all(dir);
}

TEST(TorchNovic, ExportRefusesBadVocab) {
  runtime::NovicDecoderConfig c;
  c.embed_dim = 8, c.hidden_dim = 32, c.num_heads = 1, c.num_layers = 1, c.feedfwd_dim = 8;
  c.prefix_len = 1, c.vocab_size = 4, c.token_length = 3;
  const NovicWeights w = random_novic_weights(c, 1);
  const fs::path dir = temp_dir("novic_bad");
  runtime::NovicVocab v{{"a"}, {{1, 2}}};  // no end token
  auto r = export_novic_decoder(c, w, v, {0, 1, 2, 3}, {}, (dir / "x").string());
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("'a'"), std::string::npos) << r.error().message;
  v.tokens = {{1, 0}};
  r = export_novic_decoder(c, w, v, {0, 1, 2}, {}, (dir / "x").string());
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("compact_unmap"), std::string::npos) << r.error().message;
  fs::remove_all(dir);
}

TEST(ClassifierBpe, LearnedMergesRoundTripInTheRuntimeTokenizer) {
  const std::vector<std::string> nouns = {"coffee mug", "mug",       "coffee",  "coffee table",
                                          "table lamp", "lamp",      "tea cup", "cup",
                                          "t-shirt",    "3d glasses"};
  auto m = learn_bpe_merges(nouns, 50);
  ASSERT_TRUE(m) << m.error().message;
  ASSERT_FALSE(m->empty());
  EXPECT_LT(m->size(), 50u);  // stops when no pair occurs twice
  // Count-3 pairs (coffee x3, l-a in lamp x2 + glasses) tie; the smallest, "c o", goes first.
  EXPECT_EQ(m->front(), "c o");
  const fs::path dir = temp_dir("bpe");
  const std::string path = (dir / "bpe_merges.txt").string();
  ASSERT_TRUE(write_bpe_merges(*m, path));
  auto v = build_noun_vocab(nouns, {"Coffee Mug"}, path, static_cast<int>(m->size()), 4);
  ASSERT_TRUE(v) << v.error().message;
  EXPECT_EQ(v->nouns.front(), "Coffee Mug");  // required first; "coffee mug" deduplicated
  EXPECT_GT(v->dropped, 0);  // guide nouns over 4 tokens are skipped, none silently lost
  EXPECT_EQ(v->nouns.size() + v->dropped, nouns.size());
  int longest = 0;
  for (std::size_t i = 1; i < v->tokens.size(); ++i) {
    EXPECT_LE(v->tokens[i].size(), 5u) << v->nouns[i];
    longest = std::max(longest, static_cast<int>(v->tokens[i].size()));
  }
  longest = std::max(longest, static_cast<int>(v->tokens[0].size()));
  EXPECT_EQ(v->token_length, longest + 1);
  auto tok = runtime::BpeTokenizer::load(path, static_cast<int>(m->size()));
  ASSERT_TRUE(tok) << tok.error().message;
  EXPECT_EQ(v->compact_unmap[0], tok->eot_id());
  for (std::size_t i = 0; i < v->nouns.size(); ++i) {
    std::vector<int> ids;
    for (int c : v->tokens[i]) {
      if (c != 0) ids.push_back(v->compact_unmap[c]);
    }
    auto s = tok->decode_clean(ids);
    ASSERT_TRUE(s);
    EXPECT_EQ(*s, runtime::BpeTokenizer::clean(v->nouns[i]));
  }
  auto bad = learn_bpe_merges({"caf\xc3\xa9"}, 10);
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("non-ASCII"), std::string::npos);
  fs::remove_all(dir);
}

// A tiny object pool: coloured shapes, "red disc" with two images (one is held out).
void write_pool(const fs::path& root) {
  fs::create_directories(root / "objects" / "syn");
  nlohmann::json objs = nlohmann::json::array();
  struct Def {
    const char* name;
    cv::Scalar colour;
    int shape;
  };
  const Def defs[] = {{"red disc", {255, 0, 0, 255}, 0},
                      {"red disc", {230, 30, 20, 255}, 0},
                      {"blue square", {0, 0, 255, 255}, 1},
                      {"green bar", {0, 200, 0, 255}, 2},
                      {"yellow ring", {250, 230, 0, 255}, 3}};
  int i = 0;
  for (const Def& d : defs) {
    cv::Mat rgba(40, 40, CV_8UC4, cv::Scalar::all(0));
    if (d.shape == 0) cv::circle(rgba, {20, 20}, 16, d.colour, cv::FILLED);
    if (d.shape == 1) cv::rectangle(rgba, {4, 4}, {35, 35}, d.colour, cv::FILLED);
    if (d.shape == 2) cv::rectangle(rgba, {16, 2}, {23, 37}, d.colour, cv::FILLED);
    if (d.shape == 3) cv::circle(rgba, {20, 20}, 14, d.colour, 6);
    cv::Mat bgra;
    cv::cvtColor(rgba, bgra, cv::COLOR_RGBA2BGRA);
    const std::string id = "syn-" + std::to_string(i++);
    ASSERT_TRUE(cv::imwrite((root / "objects" / "syn" / (id + ".png")).string(), bgra));
    objs.push_back({{"id", id},
                    {"name", d.name},
                    {"file", "syn/" + id + ".png"},
                    {"source", "test"},
                    {"license", "CC0-1.0"},
                    {"split", "train"}});
  }
  std::ofstream(root / "objects" / "objects.json")
      << nlohmann::json({{"version", 1}, {"objects", objs}}).dump();
}

std::vector<nlohmann::json> read_log(const fs::path& p) {
  std::vector<nlohmann::json> out;
  std::ifstream in(p);
  std::string line;
  while (std::getline(in, line)) out.push_back(nlohmann::json::parse(line));
  return out;
}

ClassifierTrainConfig tiny(const fs::path& root) {
  ClassifierTrainConfig c;
  c.data_dir = (root / "data").string();
  c.out_dir = (root / "out").string();
  c.nouns_file = (root / "nouns.txt").string();
  c.image_size = 16, c.patch_size = 8, c.width = 32, c.layers = 1, c.head_width = 32;
  c.embed_dim = 16, c.dec_hidden = 32, c.dec_heads = 2, c.dec_layers = 1, c.dec_feedfwd = 32;
  c.prefix_len = 2, c.bpe_merges = 40;
  c.epochs = 12, c.samples_per_epoch = 64, c.batch = 16, c.lr = 4e-3, c.warmup_epochs = 1;
  c.seed = 4, c.threads = 1;
  return c;
}

TEST(ClassifierTrainSmoke, LossFallsResumesAndTheDirLoadsInTheClassifier) {
  const fs::path root = temp_dir("smoke");
  write_pool(root / "data");
  std::ofstream(root / "nouns.txt") << "# guide\nred box\ngreen disc\nblue ring\n";
  ClassifierTrainConfig cfg = tiny(root);
  cfg.max_steps = 5 * 4;  // run 1: 5 epochs
  auto r1 = train_classifier(cfg);
  ASSERT_TRUE(r1) << r1.error().message;
  ASSERT_EQ(read_log(root / "out" / "train_log.jsonl").size(), 5u);
  cfg.max_steps = 0;
  cfg.resume = true;
  auto r2 = train_classifier(cfg);
  ASSERT_TRUE(r2) << r2.error().message;
  const auto log = read_log(root / "out" / "train_log.jsonl");
  ASSERT_EQ(log.size(), 12u);
  EXPECT_EQ(log.back()["epoch"], 12);
  EXPECT_EQ(log.back()["steps"], 48);
  const double first = log.front()["loss"], last = log.back()["loss"];
  std::printf("loss: epoch 1 %.4f -> epoch 12 %.4f\n", first, last);
  EXPECT_LT(last, 0.6 * first);
  // A resumed run refuses a different model.
  ClassifierTrainConfig other = cfg;
  other.layers = 2;
  auto r3 = train_classifier(other);
  ASSERT_FALSE(r3);
  EXPECT_NE(r3.error().message.find("model"), std::string::npos) << r3.error().message;

  // The classifier directory: held-out image listed, guide = object names + guide nouns.
  const fs::path model = root / "out" / "model";
  std::ifstream hin(model / "heldout.json");
  const auto held = nlohmann::json::parse(hin);
  ASSERT_EQ(held["heldout"].size(), 1u);
  EXPECT_EQ(held["heldout"][0]["id"], "syn-1");
  auto pool = make_pool();
  component::ClassifierOptions o;
  o.pool = pool.get();
  o.max_crops = 2;
  o.top_k = 5;
  auto clf = component::Classifier::configure(model.string(), o);
  ASSERT_TRUE(clf) << clf.error().message;
  const auto& names = (*clf)->target_names();
  EXPECT_EQ(names.size(), 7u);  // 4 object names + 3 guide nouns
  EXPECT_EQ((*clf)->tower_config().image_size, 16);
  cv::Mat frame(48, 64, CV_8UC3, cv::Scalar(90, 90, 90));
  cv::circle(frame, {20, 24}, 12, cv::Scalar(255, 0, 0), cv::FILLED);
  const component::ImageView view{64, 48, component::PixelFormat::kRgb8, frame.step[0], frame.data};
  component::Box boxes[2];
  boxes[0].x = 6, boxes[0].y = 10, boxes[0].w = 28, boxes[0].h = 28;
  boxes[1].x = 36, boxes[1].y = 8, boxes[1].w = 24, boxes[1].h = 30;
  component::CropClass out[2];
  ASSERT_EQ((*clf)->classify(view, boxes, 2, out), 2);
  for (const auto& cc : out) {
    ASSERT_GT(cc.count, 0);
    EXPECT_TRUE(std::find(names.begin(), names.end(), cc.best().noun) != names.end());
  }
  // Prompted mode tokenizes the class list with the model's own merges file (config.json
  // "tokenizer"); a name with a token the model does not know is an error naming it.
  component::ClassifierOptions po = o;
  po.classes = component::ClassList{"classes.txt", {"blue square", "red disc"}, {1, 2}};
  auto pc = component::Classifier::configure(model.string(), po);
  ASSERT_TRUE(pc) << pc.error().message;
  ASSERT_EQ((*pc)->classify(view, boxes, 2, out), 2);
  for (const auto& cc : out) {
    ASSERT_GT(cc.count, 0);
    const std::string n = cc.best().noun;
    EXPECT_TRUE(n == "blue square" || n == "red disc") << n;
  }
  po.classes = component::ClassList{"classes.txt", {"red disc", "zebra"}, {1, 2}};
  auto bad = component::Classifier::configure(model.string(), po);
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("zebra"), std::string::npos) << bad.error().message;
  // classifier-eval through the runtime writes its report.
  ClassifierEvalConfig ec;
  ec.model_dir = model.string();
  ec.data_dir = (root / "data").string();
  ec.out_json = (root / "eval.json").string();
  ec.augment_per_image = 3;
  auto re = eval_classifier(ec);
  ASSERT_TRUE(re) << re.error().message;
  std::ifstream ein(root / "eval.json");
  const auto ej = nlohmann::json::parse(ein);
  EXPECT_EQ(ej["heldout_images"]["images"], 1);
  EXPECT_EQ(ej["train_images_new_augmentations"]["images"], 12);  // 4 x 3
  EXPECT_GE(ej["train_images_new_augmentations"]["top5"].get<double>(), 0.0);
  fs::remove_all(root);
}

TEST(ClassifierTrain, BadInputsGiveMessages) {
  const fs::path root = temp_dir("bad");
  ClassifierTrainConfig cfg = tiny(root);
  cfg.head_width = 48;
  auto r = train_classifier(cfg);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("head_width"), std::string::npos) << r.error().message;
  cfg = tiny(root);
  auto r2 = train_classifier(cfg);  // no data dir
  ASSERT_FALSE(r2);
  EXPECT_NE(r2.error().message.find("objects.json"), std::string::npos) << r2.error().message;
  write_pool(root / "data");
  cfg.nouns_file = (root / "missing.txt").string();
  auto r3 = train_classifier(cfg);
  ASSERT_FALSE(r3);
  EXPECT_NE(r3.error().message.find("missing.txt"), std::string::npos) << r3.error().message;
  cfg = tiny(root);
  cfg.resume = true;
  std::ofstream(root / "nouns.txt") << "lamp\n";
  auto r4 = train_classifier(cfg);
  ASSERT_FALSE(r4);
  EXPECT_NE(r4.error().message.find("no checkpoint"), std::string::npos) << r4.error().message;
  ClassifierEvalConfig ec;
  ec.model_dir = (root / "nomodel").string();
  auto r5 = eval_classifier(ec);
  ASSERT_FALSE(r5);
  EXPECT_NE(r5.error().message.find("heldout.json"), std::string::npos) << r5.error().message;
  fs::remove_all(root);
}

}  // namespace
}  // namespace anomnovic::training
