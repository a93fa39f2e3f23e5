// Classifier (component/classifier.hpp): the plumbing around the tower and the decoder, on a tiny
// classifier directory (the shared novic-decoder fixture + a random tower of the same embed_dim,
// tests/support/tiny_classifier.hpp). The tower and decoder math are covered by their golden
// tests; here: n crops in one batch give bit for bit the nouns / scores of one crop at a time,
// classify() makes no heap allocation over many frames, the frame formats reach the same crops,
// prompted mode only returns class-list names, and configure errors name the file / field.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <set>
#include <string>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/component/classifier.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "random_mae.hpp"
#include "run_command.hpp"
#include "test_frames.hpp"
#include "tiny_classifier.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;
using component::Box;
using component::Classifier;
using component::ClassifierOptions;
using component::CropClass;

const std::string kFixtures = ANOMNOVIC_FIXTURES_DIR;

// w x h rgb8: a gradient with coloured rectangles (the boxes below).
std::vector<std::uint8_t> test_frame(int w, int h) {
  std::vector<std::uint8_t> px(static_cast<std::size_t>(w) * h * 3);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      std::uint8_t* p = &px[(static_cast<std::size_t>(y) * w + x) * 3];
      p[0] = static_cast<std::uint8_t>(x * 255 / w);
      p[1] = static_cast<std::uint8_t>(y * 255 / h);
      p[2] = static_cast<std::uint8_t>((x * 7 + y * 3) % 256);
      if (x >= 10 && x < 40 && y >= 10 && y < 50) p[0] = 250, p[1] = 10, p[2] = 10;
      if (x >= 90 && x < 150 && y >= 20 && y < 40) p[0] = 10, p[1] = 240, p[2] = 30;
      if (x >= 60 && x < 80 && y >= 70 && y < 110) p[0] = p[1] = p[2] = 255;
    }
  }
  return px;
}

std::vector<Box> test_boxes() {
  return {{10, 10, 30, 40, 0.9f}, {90, 20, 60, 20, 0.8f},   {60, 70, 20, 40, 0.7f},
          {0, 0, 160, 120, 0.6f}, {140, 100, 20, 20, 0.5f}, {45.5f, 33.2f, 17.3f, 9.1f, 0.4f}};
}

class ClassifierTest : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!fs::exists(kFixtures + "/novic-decoder/config.json")) {
      GTEST_SKIP() << "fixtures not found: " << kFixtures;
    }
    dir_ =
        (fs::temp_directory_path() / ("anomnovic_classifier_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    ASSERT_TRUE(testing::write_tiny_classifier(kFixtures, dir_ + "/model", 5));
    runtime::WorkerPoolConfig pc;
    pc.threads = 1;
    auto pool = runtime::WorkerPool::create(pc);
    ASSERT_TRUE(pool);
    pool_ = std::move(*pool);
    frame_ = test_frame(kW, kH);
  }
  void TearDown() override {
    if (!dir_.empty()) fs::remove_all(dir_);
  }

  ClassifierOptions options(int max_crops) {
    ClassifierOptions o;
    o.max_crops = max_crops;
    o.pool = pool_.get();
    o.isa = kernels::best_isa();
    o.max_frame_width = 320;
    o.max_frame_height = 240;
    return o;
  }
  component::ImageView view() const {
    return {kW, kH, component::PixelFormat::kRgb8, static_cast<std::size_t>(kW) * 3, frame_.data()};
  }
  std::string write_file(const std::string& name, const std::string& text) {
    const std::string p = dir_ + "/" + name;
    std::ofstream(p) << text;
    return p;
  }

  static constexpr int kW = 160, kH = 120;
  std::string dir_;
  std::unique_ptr<runtime::WorkerPool> pool_;
  std::vector<std::uint8_t> frame_;
};

void expect_same(const CropClass& a, const CropClass& b, const std::string& what) {
  ASSERT_EQ(a.count, b.count) << what;
  for (int j = 0; j < a.count; ++j) {
    const auto& x = a.top[static_cast<std::size_t>(j)];
    const auto& y = b.top[static_cast<std::size_t>(j)];
    EXPECT_EQ(x.index, y.index) << what << " rank " << j;
    EXPECT_STREQ(x.noun, y.noun) << what << " rank " << j;
    EXPECT_EQ(std::memcmp(&x.score, &y.score, sizeof(float)), 0)
        << what << " rank " << j << ": " << x.score << " vs " << y.score;
    EXPECT_EQ(std::memcmp(&x.prob, &y.prob, sizeof(float)), 0) << what << " rank " << j;
  }
}

TEST_F(ClassifierTest, OneBatchEqualsOneCropAtATimeBitForBit) {
  const std::vector<Box> boxes = test_boxes();
  const int n = static_cast<int>(boxes.size());
  for (const char* mode : {"p", "r", "greedy"}) {
    ClassifierOptions o = options(n);
    ASSERT_TRUE(component::parse_classifier_mode(mode, &o.mode));
    o.top_k = o.mode == component::ClassifierMode::kGreedy ? 1 : 4;
    auto c = Classifier::configure(dir_ + "/model", o);
    ASSERT_TRUE(c) << c.error().message;
    std::vector<CropClass> batch(static_cast<std::size_t>(n)), single(1);
    component::ClassifyTimes t;
    ASSERT_EQ((*c)->classify(view(), boxes.data(), n, batch.data(), &t), n);
    EXPECT_GT(t.tower_ms, 0.0f);
    EXPECT_GT(t.decoder_ms, 0.0f);
    std::set<float> best_scores;
    for (int i = 0; i < n; ++i) {
      const CropClass& r = batch[static_cast<std::size_t>(i)];
      ASSERT_EQ(r.count, o.top_k) << mode << " crop " << i;
      for (int j = 0; j < r.count; ++j) {
        const auto& nr = r.top[static_cast<std::size_t>(j)];
        ASSERT_GE(nr.index, 0);
        EXPECT_EQ((*c)->target_names()[static_cast<std::size_t>(nr.index)], nr.noun);
        EXPECT_FLOAT_EQ(nr.prob, std::exp(nr.score));
        if (j > 0) {
          EXPECT_GE(r.top[static_cast<std::size_t>(j - 1)].score, nr.score);
        }
      }
      best_scores.insert(r.best().score);
    }
    // The crops differ, so a batch that gave every crop the same result would be caught.
    EXPECT_GE(best_scores.size(), 3u) << mode;
    for (int i = 0; i < n; ++i) {
      ASSERT_EQ((*c)->classify(view(), &boxes[static_cast<std::size_t>(i)], 1, single.data()), 1);
      expect_same(batch[static_cast<std::size_t>(i)], single[0],
                  std::string(mode) + " crop " + std::to_string(i));
    }
    // A classifier configured for one crop gives the same too (no dependence on max_crops).
    auto c1 = Classifier::configure(dir_ + "/model", [&] {
      ClassifierOptions o1 = o;
      o1.max_crops = 1;
      return o1;
    }());
    ASSERT_TRUE(c1) << c1.error().message;
    ASSERT_EQ((*c1)->classify(view(), &boxes[2], 1, single.data()), 1);
    expect_same(batch[2], single[0], std::string(mode) + " max_crops 1");
    // Boxes beyond max_crops are not classified.
    ASSERT_EQ((*c1)->classify(view(), boxes.data(), n, single.data()), 1);
    expect_same(batch[0], single[0], std::string(mode) + " first box of many");
  }
}

TEST_F(ClassifierTest, FrameFormatsAndStepGiveTheSameCrops) {
  const std::vector<Box> boxes = test_boxes();
  const int n = static_cast<int>(boxes.size());
  ClassifierOptions o = options(n);
  o.top_k = 2;
  auto c = Classifier::configure(dir_ + "/model", o);
  ASSERT_TRUE(c) << c.error().message;
  std::vector<CropClass> ref(static_cast<std::size_t>(n)), got(static_cast<std::size_t>(n));
  ASSERT_EQ((*c)->classify(view(), boxes.data(), n, ref.data()), n);
  // bgr8 with a padded step.
  const std::size_t step = kW * 3 + 13;
  std::vector<std::uint8_t> bgr(step * kH, 0);
  for (int y = 0; y < kH; ++y) {
    for (int x = 0; x < kW; ++x) {
      const std::uint8_t* s = &frame_[(static_cast<std::size_t>(y) * kW + x) * 3];
      std::uint8_t* d = &bgr[step * y + x * 3];
      d[0] = s[2], d[1] = s[1], d[2] = s[0];
    }
  }
  ASSERT_EQ((*c)->classify({kW, kH, component::PixelFormat::kBgr8, step, bgr.data()}, boxes.data(),
                           n, got.data()),
            n);
  for (int i = 0; i < n; ++i) expect_same(ref[i], got[i], "bgr8 crop " + std::to_string(i));
  // mono8 equals rgb8 with the value replicated.
  std::vector<std::uint8_t> mono(static_cast<std::size_t>(kW) * kH), rgb(frame_.size());
  for (std::size_t i = 0; i < mono.size(); ++i) {
    mono[i] = frame_[i * 3 + 1];
    rgb[i * 3] = rgb[i * 3 + 1] = rgb[i * 3 + 2] = mono[i];
  }
  ASSERT_EQ((*c)->classify({kW, kH, component::PixelFormat::kMono8, kW, mono.data()}, boxes.data(),
                           n, got.data()),
            n);
  ASSERT_EQ((*c)->classify({kW, kH, component::PixelFormat::kRgb8, kW * 3, rgb.data()},
                           boxes.data(), n, ref.data()),
            n);
  for (int i = 0; i < n; ++i) expect_same(ref[i], got[i], "mono8 crop " + std::to_string(i));
  // Refused frames: too large, step too small, negative count.
  EXPECT_EQ((*c)->classify({400, 10, component::PixelFormat::kRgb8, 1200, frame_.data()},
                           boxes.data(), 1, got.data()),
            -1);
  EXPECT_EQ((*c)->classify({kW, kH, component::PixelFormat::kRgb8, kW * 3 - 1, frame_.data()},
                           boxes.data(), 1, got.data()),
            -1);
  EXPECT_EQ((*c)->classify(view(), boxes.data(), -1, got.data()), -1);
  EXPECT_EQ((*c)->classify(view(), boxes.data(), 0, got.data()), 0);
}

TEST_F(ClassifierTest, ClassifyMakesNoHeapAllocationOverManyFrames) {
  const std::vector<Box> boxes = test_boxes();
  const int n = static_cast<int>(boxes.size());
  ClassifierOptions o = options(n);
  o.top_k = 3;
  auto c = Classifier::configure(dir_ + "/model", o);
  ASSERT_TRUE(c) << c.error().message;
  std::vector<CropClass> out(static_cast<std::size_t>(n));
  std::vector<std::uint8_t> bgr(frame_.size());
  for (std::size_t i = 0; i < bgr.size(); ++i) bgr[i] = frame_[bgr.size() - 1 - i];
  ASSERT_EQ((*c)->classify(view(), boxes.data(), n, out.data()), n);  // warm up
  component::ClassifyTimes t;
  int total = 0;
  {
    testing::AllocCounter counter;
    for (int f = 0; f < 20; ++f) {
      const int m = 1 + f % n;
      if (f % 2 == 0) {
        total += (*c)->classify(view(), boxes.data(), m, out.data(), &t);
      } else {
        total += (*c)->classify({kW - f, kH - f, component::PixelFormat::kBgr8,
                                 static_cast<std::size_t>(kW) * 3, bgr.data()},
                                boxes.data() + 3, m > 3 ? 3 : m, out.data(), &t);
      }
    }
    EXPECT_EQ(counter.allocations(), 0u);
  }
  EXPECT_GT(total, 20);
}

TEST_F(ClassifierTest, PromptedModeReturnsOnlyClassListNames) {
  std::ifstream f(dir_ + "/model/config.json");
  const nlohmann::json j = nlohmann::json::parse(f);
  const auto& nouns = j.at("vocab").at("nouns");
  std::string text = "\n";
  std::set<std::string> classes;
  for (int i : {3, 17, 42, 64, 99}) {
    const std::string noun = nouns.at(static_cast<std::size_t>(i)).get<std::string>();
    text += "  " + noun + "\n\n";
    classes.insert(noun);
  }
  auto list = component::load_class_list(write_file("classes.txt", text));
  ASSERT_TRUE(list) << list.error().message;
  ASSERT_EQ(list->names.size(), 5u);
  EXPECT_EQ(list->lines[0], 2);
  const std::vector<Box> boxes = test_boxes();
  const int n = static_cast<int>(boxes.size());
  for (auto mode : {component::ClassifierMode::kPlain, component::ClassifierMode::kRenorm}) {
    ClassifierOptions o = options(n);
    o.classes = *list;
    o.mode = mode;
    o.beam = 5;
    o.top_k = 5;
    auto c = Classifier::configure(dir_ + "/model", o);
    ASSERT_TRUE(c) << c.error().message;
    EXPECT_TRUE((*c)->prompted());
    std::vector<CropClass> out(static_cast<std::size_t>(n));
    ASSERT_EQ((*c)->classify(view(), boxes.data(), n, out.data()), n);
    for (int i = 0; i < n; ++i) {
      // All five classes are reachable, so each crop ranks all five, each once.
      ASSERT_EQ(out[i].count, 5) << "crop " << i;
      std::set<std::string> seen;
      for (int r = 0; r < out[i].count; ++r) {
        const auto& nr = out[i].top[static_cast<std::size_t>(r)];
        EXPECT_EQ(classes.count(nr.noun), 1u) << nr.noun;
        ASSERT_GE(nr.index, 0);
        ASSERT_LT(nr.index, 5);
        EXPECT_EQ(list->names[static_cast<std::size_t>(nr.index)], nr.noun);
        seen.insert(nr.noun);
      }
      EXPECT_EQ(seen.size(), 5u);
    }
  }
}

TEST_F(ClassifierTest, ConfigureErrorsNameTheFileAndField) {
  auto expect_error = [&](const std::string& dir, const ClassifierOptions& o,
                          std::vector<std::string> parts) {
    auto c = Classifier::configure(dir, o);
    ASSERT_FALSE(c);
    for (const std::string& p : parts) {
      EXPECT_NE(c.error().message.find(p), std::string::npos)
          << "'" << p << "' not in: " << c.error().message;
    }
  };
  const std::string m = dir_ + "/model";
  // Missing tower directory.
  fs::create_directories(dir_ + "/notower");
  for (const char* f : {"/config.json", "/model.safetensors"}) {
    fs::copy_file(m + f, dir_ + "/notower" + f);
  }
  expect_error(dir_ + "/notower", options(2), {dir_ + "/notower/tower", "missing"});
  // embed_dim mismatch: a tower of width 48.
  fs::create_directories(dir_ + "/wide");
  for (const char* f : {"/config.json", "/model.safetensors"}) {
    fs::copy_file(m + f, dir_ + "/wide" + f);
  }
  ASSERT_TRUE(testing::write_random_tower(dir_ + "/wide/tower", 48, 1));
  expect_error(dir_ + "/wide", options(2),
               {"embed_dim", dir_ + "/wide/tower/config.json", "(48)", "model.embed_dim",
                dir_ + "/wide/config.json", "(32)"});
  // Class lists: empty, duplicate, unknown token, missing file.
  ClassifierOptions o = options(2);
  o.classes = component::ClassList{};
  o.classes->source = "empty.txt";
  expect_error(m, o, {"empty.txt", "empty"});
  auto dup = component::load_class_list(write_file("dup.txt", "bream\nbus depot\nbream\n"));
  ASSERT_TRUE(dup);
  o.classes = *dup;
  expect_error(m, o, {dir_ + "/dup.txt:3", "duplicate", "bream", "dup.txt:1"});
  auto unknown = component::load_class_list(write_file("unk.txt", "bream\nxylophone\n"));
  ASSERT_TRUE(unknown);
  o.classes = *unknown;
  expect_error(m, o, {dir_ + "/unk.txt:2", "xylophone", "not in the model vocabulary"});
  auto missing = component::load_class_list(dir_ + "/nothere.txt");
  ASSERT_FALSE(missing);
  EXPECT_NE(missing.error().message.find(dir_ + "/nothere.txt"), std::string::npos);
  // Option values.
  o = options(0);
  expect_error(m, o, {"max_crops", "got 0"});
  o = options(2);
  o.beam = 3;
  o.top_k = 4;
  expect_error(m, o, {"top_k", "got 4"});
  o = options(2);
  o.pool = nullptr;
  expect_error(m, o, {"pool"});
  expect_error(dir_ + "/nomodel", options(2), {dir_ + "/nomodel", "not a directory"});
}

TEST_F(ClassifierTest, PipelineFillsNounsAndStageTimesWithoutAllocating) {
  ASSERT_TRUE(testing::write_random_mae(testing::tiny_mae_config(), dir_ + "/mae", 5));
  component::PipelineConfig pc;
  pc.model_dir = dir_ + "/mae";
  pc.max_detections = 8;
  pc.max_frame_width = 320;
  pc.max_frame_height = 240;
  testing::loose_localize(pc.localize);
  pc.localize.anomaly_threshold = 0.5f;  // 6 boxes on this frame with this random MAE
  pc.localize.recon_threshold = 0.5f;
  const int w = 200, h = 150;
  const std::vector<std::uint8_t> px = test_frame(w, h);
  const component::FrameView f{w, h, component::PixelFormat::kRgb8, static_cast<std::size_t>(w) * 3,
                               px.data()};

  // Without a classifier: class-agnostic, no classes, zero classifier times.
  auto plain = component::Pipeline::configure(pc);
  ASSERT_TRUE(plain) << plain.error().message;
  EXPECT_EQ(plain->classifier(), nullptr);
  component::Detections d0 = plain->make_detections();
  EXPECT_TRUE(d0.classes.empty());
  ASSERT_EQ(plain->process(f, d0), component::ProcessStatus::kOk);
  ASSERT_GT(d0.count, 2) << "thresholds give too few boxes on the random MAE: the test is void";
  EXPECT_EQ(d0.classified, 0);
  EXPECT_EQ(d0.times.tower_ms, 0.0f);
  EXPECT_EQ(d0.times.decoder_ms, 0.0f);

  pc.classifier_dir = dir_ + "/model";
  pc.classifier.max_crops = 2;  // fewer than the boxes: the rest stay unclassified
  pc.classifier.top_k = 3;
  auto p = component::Pipeline::configure(pc);
  ASSERT_TRUE(p) << p.error().message;
  ASSERT_NE(p->classifier(), nullptr);
  component::Detections d = p->make_detections();
  ASSERT_EQ(d.classes.size(), 8u);
  ASSERT_EQ(p->process(f, d), component::ProcessStatus::kOk);
  ASSERT_EQ(d.count, d0.count);
  for (int i = 0; i < d.count; ++i) {
    const Box &x = d.boxes[i], &y = d0.boxes[i];
    EXPECT_TRUE(x.x == y.x && x.y == y.y && x.w == y.w && x.h == y.h && x.score == y.score)
        << "box " << i;
  }
  EXPECT_EQ(d.classified, 2);
  EXPECT_GT(d.times.crops_ms, 0.0f);
  EXPECT_GT(d.times.tower_ms, 0.0f);
  EXPECT_GT(d.times.decoder_ms, 0.0f);
  EXPECT_GE(d.times.total_ms, d.times.mae_ms + d.times.tower_ms + d.times.decoder_ms);

  // The same boxes through a separately configured Classifier give the same nouns and scores.
  ClassifierOptions o = options(2);
  o.top_k = 3;
  o.isa = p->isa();
  auto c = Classifier::configure(dir_ + "/model", o);
  ASSERT_TRUE(c) << c.error().message;
  std::vector<CropClass> ref(2);
  ASSERT_EQ((*c)->classify(f, d.boxes.data(), d.count, ref.data()), 2);
  for (int i = 0; i < 2; ++i) {
    ASSERT_GT(d.classes[i].count, 0);
    expect_same(ref[i], d.classes[i], "pipeline box " + std::to_string(i));
  }
  for (int i = 2; i < d.count; ++i) {
    EXPECT_EQ(d.classes[i].count, 0) << i;
    EXPECT_STREQ(d.classes[i].best().noun, "") << i;
  }

  // No allocation per frame, with the classifier.
  const std::vector<std::uint8_t> other = testing::blob_frame_rgb(w, h, 8);
  {
    testing::AllocCounter counter;
    for (int i = 0; i < 10; ++i) {
      ASSERT_EQ(
          p->process(i % 2 ? f
                           : component::FrameView{w, h, component::PixelFormat::kRgb8,
                                                  static_cast<std::size_t>(w) * 3, other.data()},
                     d),
          component::ProcessStatus::kOk);
    }
    EXPECT_EQ(counter.allocations(), 0u);
  }
  // A bad classifier directory is a configure error naming it.
  pc.classifier_dir = dir_ + "/mae";
  auto bad = component::Pipeline::configure(pc);
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find(dir_ + "/mae/tower"), std::string::npos)
      << bad.error().message;
}

// `anomnovic infer classifier` = Classifier on the whole image = `infer tower` + `infer decoder`.
TEST_F(ClassifierTest, InferClassifierCliEqualsTowerThenDecoder) {
  const std::string img = dir_ + "/frame.ppm";
  {
    std::ofstream f(img, std::ios::binary);
    f << "P6\n" << kW << " " << kH << "\n255\n";
    f.write(reinterpret_cast<const char*>(frame_.data()),
            static_cast<std::streamsize>(frame_.size()));
  }
  const std::string cli = std::string(ANOMNOVIC_CLI_PATH) + " infer ";
  const std::string isa = std::string(" --isa ") + kernels::to_string(kernels::best_isa());
  const std::string m = dir_ + "/model";
  auto json_of = [](const testing::RunResult& r) {
    const auto b = r.output.find_first_of("[{");
    return nlohmann::json::parse(r.output.substr(b == std::string::npos ? 0 : b));
  };
  testing::RunResult r = testing::run_command(cli + "classifier --model " + m + " --image " + img +
                                              " --beam 5 --json" + isa);
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json cls = json_of(r);
  const auto& results = cls.at("results");
  ASSERT_EQ(results.size(), 5u) << cls.dump();

  // In process, the same crop settings.
  ClassifierOptions o = options(1);
  o.beam = 5;
  o.top_k = 5;
  o.crop.dilation = 1.0f;
  o.crop.square = false;
  o.crop.border = component::CropBorder::kClip;
  auto c = Classifier::configure(m, o);
  ASSERT_TRUE(c) << c.error().message;
  const Box whole{0, 0, static_cast<float>(kW), static_cast<float>(kH), 1.0f};
  CropClass ref;
  ASSERT_EQ((*c)->classify(view(), &whole, 1, &ref), 1);
  ASSERT_EQ(ref.count, 5);

  r = testing::run_command(cli + "tower --model " + m + "/tower --image " + img + " --out " + dir_ +
                           "/emb.npy" + isa);
  ASSERT_EQ(r.exit_code, 0) << r.output;
  r = testing::run_command(cli + "decoder --model " + m + " --embeddings " + dir_ +
                           "/emb.npy --beam 5 --json" + isa);
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json dec = json_of(r);
  const auto& dres = dec.at(0).at("results");
  ASSERT_EQ(dres.size(), 5u);
  for (int i = 0; i < 5; ++i) {
    const auto& x = results.at(static_cast<std::size_t>(i));
    const auto& nr = ref.top[static_cast<std::size_t>(i)];
    EXPECT_EQ(x.at("noun").get<std::string>(), nr.noun) << i;
    EXPECT_EQ(x.at("index").get<int>(), nr.index) << i;
    EXPECT_EQ(static_cast<float>(x.at("prob").get<double>()), nr.prob) << i;
    EXPECT_EQ(static_cast<float>(x.at("score").get<double>()), nr.score) << i;
    EXPECT_EQ(dres.at(static_cast<std::size_t>(i)).at("noun").get<std::string>(), nr.noun) << i;
    EXPECT_EQ(static_cast<float>(dres.at(static_cast<std::size_t>(i)).at("score").get<double>()),
              nr.score)
        << i;
  }
  // Prompted, and a bad mode.
  { std::ofstream(dir_ + "/two.txt") << "bream\nbus depot\n"; }
  r = testing::run_command(cli + "classifier --model " + m + " --image " + img + " --classes " +
                           dir_ + "/two.txt --beam 2 --json");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json pr = json_of(r);
  EXPECT_TRUE(pr.at("prompted").get<bool>());
  ASSERT_EQ(pr.at("results").size(), 2u);
  for (const auto& x : pr.at("results")) {
    const std::string n = x.at("noun");
    EXPECT_TRUE(n == "bream" || n == "bus depot") << n;
  }
  r = testing::run_command(cli + "classifier --model " + m + " --image " + img + " --mode x");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--mode"), std::string::npos) << r.output;
  r = testing::run_command(cli + "classifier --model " + m + "/tower --image " + img);
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find(m + "/tower"), std::string::npos) << r.output;
}

}  // namespace
}  // namespace anomnovic
