// Tests of the MAE training side: loss weights (hand-computed), schedules, the pasting
// augmentation's invariants, masked forward, and a smoke run (tiny model, a few epochs on a
// synthetic workspace written here) whose loss falls and whose exported model loads in the
// runtime and matches libtorch's forward.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>

#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/worker_pool.hpp"
#include "anomnovic/training/augment.hpp"
#include "anomnovic/training/mae_train.hpp"

namespace anomnovic::training {
namespace {

namespace fs = std::filesystem;

fs::path temp_dir(const std::string& name) {
  fs::path p =
      fs::temp_directory_path() / ("anomnovic_train_" + name + "_" + std::to_string(getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

TEST(MaeLoss, WeightsAppliedAsSpecified) {
  // B = 1, S = 1 x 2 pixels. Pixel 0: table, anomalous; pixel 1: off the table, normal.
  torch::Tensor out = torch::zeros({1, 5, 1, 2});
  out[0][0][0][0] = 1.0;  // rgb error 1 at pixel 0, channel 0
  out[0][1][0][1] = 2.0;  // rgb error 2 at pixel 1 (off table: must not count)
  out[0][3][0][0] = 0.0;  // table logit 0 -> p 0.5 at both pixels
  out[0][4][0][0] = 0.0;  // anomaly logits 0
  torch::Tensor target = torch::zeros({1, 3, 1, 2});
  torch::Tensor table = torch::tensor({1.0f, 0.0f}).reshape({1, 1, 1, 2});
  torch::Tensor anomaly = torch::tensor({1.0f, 0.0f}).reshape({1, 1, 1, 2});
  const LossTerms l = mae_loss(out, target, table, anomaly);
  // L_r = mean over 6 values of w * e^2 = (6 * 1^2) / 6 = 1.
  EXPECT_NEAR(l.recon.item<double>(), 1.0, 1e-6);
  // L_t = mean BCE(0.5, {1, 0}) = ln 2.
  EXPECT_NEAR(l.table.item<double>(), std::log(2.0), 1e-6);
  // L_a = mean({11 ln 2, 1 ln 2}) = 6 ln 2.
  EXPECT_NEAR(l.anomaly.item<double>(), 6 * std::log(2.0), 1e-6);
  EXPECT_NEAR(l.total.item<double>(), 10 * 1.0 + 2 * std::log(2.0) + 6 * std::log(2.0), 1e-5);
}

TEST(MaeLoss, AnomalousTablePixelsCountSixTimes) {
  torch::Tensor out = torch::zeros({1, 5, 1, 2});
  out[0][1][0][0] = 1.0;  // error 1 at pixel 0 (table, normal)
  out[0][1][0][1] = 1.0;  // error 1 at pixel 1 (table, anomalous)
  torch::Tensor target = torch::zeros({1, 3, 1, 2});
  torch::Tensor table = torch::ones({1, 1, 1, 2});
  torch::Tensor anomaly = torch::tensor({0.0f, 1.0f}).reshape({1, 1, 1, 2});
  EXPECT_NEAR(mae_loss(out, target, table, anomaly).recon.item<double>(), (1.0 + 6.0) / 6, 1e-6);
}

TEST(Schedule, WarmupCosineAndMaskRatio) {
  Schedule s;
  s.base_lr = 6e-4, s.epochs = 2000, s.warmup_epochs = 40;
  const double peak = 6e-4 * 192 / 256;  // the paper's batch 192
  EXPECT_DOUBLE_EQ(learning_rate(s, 192, 0.0), 0.0);
  EXPECT_NEAR(learning_rate(s, 192, 20.0), peak / 2, 1e-12);
  EXPECT_NEAR(learning_rate(s, 192, 40.0), peak, 1e-12);
  EXPECT_NEAR(learning_rate(s, 192, 1020.0), peak / 2, 1e-12);  // half-way through the cosine
  EXPECT_NEAR(learning_rate(s, 192, 2000.0), 0.0, 1e-12);
  EXPECT_EQ(first_unmasked_epoch(s), 1600);  // "after 1600 of the 2000 training epochs"
  EXPECT_DOUBLE_EQ(mask_ratio(s, 1599, 1.0), 0.3);
  EXPECT_DOUBLE_EQ(mask_ratio(s, 10, 0.5), 0.15);
  EXPECT_DOUBLE_EQ(mask_ratio(s, 1600, 0.7), 0.0);
  EXPECT_DOUBLE_EQ(mask_ratio(s, 1999, 0.7), 0.0);
}

// A workspace-like frame: a textured "table" quadrilateral on a dark background.
void synthetic_frame(int w, int h, std::uint64_t seed, cv::Mat& img, cv::Mat& mask) {
  std::mt19937_64 rng(seed);
  img = cv::Mat(h, w, CV_8UC3);
  cv::randu(img, cv::Scalar::all(20), cv::Scalar::all(60));
  mask = cv::Mat::zeros(h, w, CV_8UC1);
  std::uniform_real_distribution<double> j(-0.05, 0.05);
  std::vector<cv::Point> quad = {{int(w * (0.15 + j(rng))), int(h * (0.35 + j(rng)))},
                                 {int(w * (0.85 + j(rng))), int(h * (0.35 + j(rng)))},
                                 {int(w * (0.98 + j(rng))), h - 1},
                                 {int(w * (0.02 + j(rng))), h - 1}};
  cv::fillConvexPoly(mask, quad, 255);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      if (!mask.at<std::uint8_t>(y, x)) continue;
      const int v = 150 + int(30 * std::sin(x * 0.3) * std::sin(y * 0.05));
      img.at<cv::Vec3b>(y, x) =
          cv::Vec3b(cv::saturate_cast<std::uint8_t>(v + 30), cv::saturate_cast<std::uint8_t>(v),
                    cv::saturate_cast<std::uint8_t>(v - 40));
    }
  }
}

std::vector<Sprite> synthetic_sprites() {
  std::vector<Sprite> out;
  const cv::Scalar colours[] = {
      {230, 40, 40, 255}, {40, 200, 60, 255}, {40, 60, 220, 255}, {240, 240, 60, 255}};
  for (int i = 0; i < 4; ++i) {
    Sprite s;
    s.id = "syn-" + std::to_string(i), s.name = "thing " + std::to_string(i);
    s.source = "test", s.license = "CC0-1.0", s.split = "train";
    s.rgba = cv::Mat::zeros(40 + 8 * i, 32, CV_8UC4);
    cv::ellipse(s.rgba, {16, (40 + 8 * i) / 2}, {14, (40 + 8 * i) / 2 - 2}, 0, 0, 360, colours[i],
                cv::FILLED, cv::LINE_AA);
    out.push_back(s);
  }
  return out;
}

TEST(Augment, PastingStaysInsideTheTableAndTargetsExcludeIt) {
  cv::Mat img, mask;
  synthetic_frame(320, 240, 5, img, mask);
  const auto sprites = synthetic_sprites();
  AugmentConfig cfg;
  cfg.p_shadow = 0.0;
  int pasted_total = 0;
  for (int trial = 0; trial < 40; ++trial) {
    std::mt19937_64 r1(1000 + trial), r2(1000 + trial);
    const Sample s = make_sample(img, mask, sprites, cfg, r1);
    const Sample clean = make_sample(img, mask, {}, cfg, r2);
    ASSERT_EQ(s.input.size(), cv::Size(224, 224));
    // Targets do not contain the pasted objects: identical to the same sample without pasting.
    ASSERT_EQ(cv::norm(s.target, clean.target, cv::NORM_INF), 0.0) << trial;
    ASSERT_EQ(cv::norm(s.table, clean.table, cv::NORM_INF), 0.0) << trial;
    ASSERT_EQ(cv::countNonZero(clean.anomaly), 0);
    for (int y = 0; y < 224; ++y) {
      for (int x = 0; x < 224; ++x) {
        const bool on_table = s.table.at<std::uint8_t>(y, x) != 0;
        if (!on_table) {
          // Pasting never writes outside the table mask.
          ASSERT_EQ(s.input.at<cv::Vec3b>(y, x), s.target.at<cv::Vec3b>(y, x)) << y << "," << x;
          ASSERT_EQ(s.anomaly.at<std::uint8_t>(y, x), 0);
        }
        if (s.anomaly.at<std::uint8_t>(y, x)) {
          ASSERT_TRUE(on_table);
        }
      }
    }
    pasted_total += s.pasted;
    // Every pixel that changed is anomalous, or an edge next to one, or part of a sprite whose
    // alpha stayed at or below 0.5 everywhere (rare: tiny, anti-aliased pastes).
    cv::Mat diff;
    cv::absdiff(s.input, s.target, diff);
    cv::Mat changed;
    cv::cvtColor(diff, changed, cv::COLOR_RGB2GRAY);
    cv::Mat near_anomaly;
    cv::dilate(s.anomaly, near_anomaly, cv::Mat::ones(5, 5, CV_8U));
    cv::Mat outside = (changed > 0) & (near_anomaly == 0);
    EXPECT_LE(cv::countNonZero(outside), 0.02 * std::max(1, cv::countNonZero(changed))) << trial;
  }
  EXPECT_GT(pasted_total, 40 * 2);  // at least 2 per sample on average actually land
}

TEST(Augment, ShadowsDarkenOnlyTheTableAndAreNotAnomalies) {
  cv::Mat img, mask;
  synthetic_frame(320, 240, 6, img, mask);
  AugmentConfig cfg;
  cfg.p_shadow = 1.0;
  std::mt19937_64 rng(9);
  const Sample s = make_sample(img, mask, synthetic_sprites(), cfg, rng);
  cv::Mat off_table = s.table == 0;
  cv::Mat diff;
  cv::absdiff(s.input, s.target, diff);
  cv::Mat changed;
  cv::cvtColor(diff, changed, cv::COLOR_RGB2GRAY);
  EXPECT_EQ(cv::countNonZero(changed & off_table), 0);
}

TEST(Augment, SameGeneratorStateSameSample) {
  cv::Mat img, mask;
  synthetic_frame(320, 240, 7, img, mask);
  const auto sprites = synthetic_sprites();
  std::mt19937_64 a(42), b(42), c(43);
  const Sample sa = make_sample(img, mask, sprites, {}, a);
  const Sample sb = make_sample(img, mask, sprites, {}, b);
  const Sample sc = make_sample(img, mask, sprites, {}, c);
  EXPECT_EQ(cv::norm(sa.input, sb.input, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(sa.anomaly, sb.anomaly, cv::NORM_INF), 0.0);
  EXPECT_GT(cv::norm(sa.input, sc.input, cv::NORM_L1), 0.0);
}

// boundary_px's gap on a hand-made owner map: sprite 1 in columns 2-5, sprite 2 in columns 6-9
// (touching), sprite 3 alone in columns 14-15; rows 1-3.
TEST(Augment, SeparateTouchingClearsOnlyWhereTwoSpritesMeet) {
  cv::Mat owner = cv::Mat::zeros(5, 18, CV_16UC1);
  owner(cv::Rect(2, 1, 4, 3)).setTo(1);
  owner(cv::Rect(6, 1, 4, 3)).setTo(2);
  owner(cv::Rect(14, 1, 2, 3)).setTo(3);
  for (int d : {0, 1, 2}) {
    cv::Mat anomaly = (owner > 0);  // 255 on every sprite pixel
    separate_touching(owner, d, anomaly);
    for (int y = 0; y < 5; ++y) {
      for (int x = 0; x < 18; ++x) {
        const bool sprite = owner.at<std::uint16_t>(y, x) != 0;
        // Within d columns of the 5 | 6 border; sprite 3 is more than 2 columns from the others.
        const bool gap = d > 0 && x >= 6 - d && x <= 5 + d && x >= 2 && x <= 9;
        const int want = sprite && !gap ? 255 : 0;
        ASSERT_EQ(anomaly.at<std::uint8_t>(y, x), want) << "d " << d << " at " << x << "," << y;
      }
    }
  }
  // Diagonal contact counts (Chebyshev distance): a pixel of sprite 2 at (10, 4) touches (9, 3).
  owner.at<std::uint16_t>(4, 10) = 1;
  cv::Mat anomaly = (owner > 0);
  separate_touching(owner, 1, anomaly);
  EXPECT_EQ(anomaly.at<std::uint8_t>(4, 10), 0);
  EXPECT_EQ(anomaly.at<std::uint8_t>(3, 9), 0);
  EXPECT_EQ(anomaly.at<std::uint8_t>(2, 9), 255);  // (10, 4) is 2 rows away
}

// boundary_px changes the anomaly target only: the same draws give the same input, targets and
// table, and the anomaly target loses exactly the pixels next to another sprite.
TEST(Augment, BoundaryGapChangesOnlyTheAnomalyTarget) {
  cv::Mat img, mask;
  synthetic_frame(320, 240, 5, img, mask);
  const auto sprites = synthetic_sprites();
  AugmentConfig plain, gap;
  gap.boundary_px = 2;
  plain.paste_min = gap.paste_min = 20;  // crowded: sprites touch
  int cleared = 0;
  for (int trial = 0; trial < 10; ++trial) {
    std::mt19937_64 r1(500 + trial), r2(500 + trial);
    const Sample a = make_sample(img, mask, sprites, plain, r1);
    const Sample b = make_sample(img, mask, sprites, gap, r2);
    ASSERT_EQ(cv::norm(a.input, b.input, cv::NORM_INF), 0.0) << trial;
    ASSERT_EQ(cv::norm(a.target, b.target, cv::NORM_INF), 0.0) << trial;
    ASSERT_EQ(cv::norm(a.table, b.table, cv::NORM_INF), 0.0) << trial;
    ASSERT_EQ(a.pasted, b.pasted) << trial;
    // b's anomaly pixels are a subset of a's.
    ASSERT_EQ(cv::countNonZero(b.anomaly & ~a.anomaly), 0) << trial;
    cleared += cv::countNonZero(a.anomaly & ~b.anomaly);
  }
  EXPECT_GT(cleared, 100);  // crowded samples do have touching sprites
  gap.boundary_px = 9;
  EXPECT_NE(validate(gap).find("boundary_px"), std::string::npos);
}

TEST(Augment, ValidateNamesTheField) {
  AugmentConfig c;
  c.paste_max = 1, c.paste_min = 3;
  EXPECT_NE(validate(c).find("paste_max"), std::string::npos);
  c = {};
  c.p_rotate = 1.5;
  EXPECT_NE(validate(c).find("p_rotate"), std::string::npos);
  EXPECT_TRUE(validate(AugmentConfig{}).empty());
}

MaeConfig tiny_config() {
  MaeConfig m;
  m.image_size = 64, m.patch_size = 16;
  m.enc_width = 64, m.enc_depth = 1, m.enc_heads = 2;
  m.dec_width = 64, m.dec_depth = 1, m.dec_heads = 2;
  return m;
}

TEST(TorchMaeMasked, ZeroRatioIsForwardAndMaskingChangesTheOutput) {
  torch::NoGradGuard ng;
  TorchMae m(tiny_config(), 3, MaeInit::kMae);
  m.eval();
  torch::manual_seed(1);
  const torch::Tensor x = torch::randn({2, 3, 64, 64});
  at::Generator g = at::detail::createCPUGenerator(5);
  const torch::Tensor full = m.forward(x);
  EXPECT_TRUE(torch::equal(m.forward_masked(x, 0.0, g), full));
  const torch::Tensor masked = m.forward_masked(x, 0.5, g);
  EXPECT_EQ(masked.sizes(), full.sizes());
  EXPECT_GT((masked - full).abs().max().item<double>(), 1e-4);
}

// --init-grow: a model with more blocks than the file reads the file's blocks into its first
// ones; the new blocks are the identity (their residual branches' last Linear zeroed), so the
// grown model computes exactly what the file's model computes, and they still train.
TEST(MaeLoadWeights, GrowAppendsIdentityBlocksThatTrain) {
  const fs::path root = temp_dir("grow");
  MaeConfig small = tiny_config();
  small.enc_depth = 2;
  TorchMae from(small, 4, MaeInit::kPerturbed);
  from.eval();
  ASSERT_TRUE(export_mae(from, small, (root / "small").string()));
  MaeConfig deep = small;
  deep.enc_depth = 3;
  deep.dec_depth = 3;
  TorchMae grown(deep, 9, MaeInit::kPerturbed);
  grown.eval();
  torch::manual_seed(2);
  const torch::Tensor x = torch::randn({2, 3, 64, 64});
  torch::Tensor want;
  {
    torch::NoGradGuard ng;
    want = from.forward(x);
  }
  // Without grow the missing blocks are refused, naming a tensor of one.
  auto refused = load_mae_weights(grown, (root / "small").string());
  ASSERT_FALSE(refused);
  EXPECT_NE(refused.error().message.find("blocks.2."), std::string::npos)
      << refused.error().message;
  ASSERT_TRUE(load_mae_weights(grown, (root / "small").string(), /*grow=*/true));
  {
    torch::NoGradGuard ng;
    EXPECT_TRUE(torch::equal(grown.forward(x), want));
  }
  // Only the new blocks' attn.proj and mlp.fc2 are zero; their other weights keep the init.
  for (const auto& p : grown.named_parameters()) {
    const std::string& n = p.key();
    const bool is_new = n.rfind("blocks.2.", 0) == 0 || n.rfind("decoder_blocks.1.", 0) == 0 ||
                        n.rfind("decoder_blocks.2.", 0) == 0;
    const bool zeroed = is_new && (n.find(".attn.proj.") != std::string::npos ||
                                   n.find(".mlp.fc2.") != std::string::npos);
    EXPECT_EQ(p.value().abs().max().item<float>() == 0.0f, zeroed) << n;
  }
  // The zeroed projections get a gradient: the new blocks are not dead.
  grown.train();
  grown.zero_grad();
  grown.forward(x).square().mean().backward();
  for (const char* n : {"blocks.2.attn.proj.weight", "blocks.2.mlp.fc2.weight",
                        "decoder_blocks.2.attn.proj.weight", "decoder_blocks.1.mlp.fc2.weight"}) {
    const torch::Tensor g = grown.named_parameters()[n].grad();
    ASSERT_TRUE(g.defined()) << n;
    EXPECT_GT(g.abs().max().item<float>(), 0.0f) << n;
  }
  // Growing never drops blocks: the deeper file into the smaller model is refused.
  ASSERT_TRUE(export_mae(grown, deep, (root / "deep").string()));
  TorchMae shallow(small, 4, MaeInit::kPerturbed);
  auto dropped = load_mae_weights(shallow, (root / "deep").string(), /*grow=*/true);
  ASSERT_FALSE(dropped);
  EXPECT_NE(dropped.error().message.find("the file has 3 blocks, the model 2"), std::string::npos)
      << dropped.error().message;
  fs::remove_all(root);
}

// Writes a small synthetic workspace train dir and an object pool.
void write_synthetic_workspace(const fs::path& root, int n) {
  fs::create_directories(root / "train" / "images");
  fs::create_directories(root / "train" / "table_masks");
  for (int i = 0; i < n; ++i) {
    cv::Mat img, mask;
    synthetic_frame(160, 120, 100 + i, img, mask);
    char name[32];
    std::snprintf(name, sizeof name, "%06d.png", i);
    cv::Mat bgr;
    cv::cvtColor(img, bgr, cv::COLOR_RGB2BGR);
    ASSERT_TRUE(cv::imwrite((root / "train" / "images" / name).string(), bgr));
    ASSERT_TRUE(cv::imwrite((root / "train" / "table_masks" / name).string(), mask));
  }
  fs::create_directories(root / "data" / "objects" / "syn");
  nlohmann::json objs = nlohmann::json::array();
  for (const Sprite& s : synthetic_sprites()) {
    cv::Mat bgra;
    cv::cvtColor(s.rgba, bgra, cv::COLOR_RGBA2BGRA);
    ASSERT_TRUE(cv::imwrite((root / "data" / "objects" / "syn" / (s.id + ".png")).string(), bgra));
    objs.push_back({{"id", s.id},
                    {"name", s.name},
                    {"file", "syn/" + s.id + ".png"},
                    {"source", s.source},
                    {"license", s.license},
                    {"split", "train"}});
  }
  std::ofstream(root / "data" / "objects" / "objects.json")
      << nlohmann::json({{"version", 1}, {"objects", objs}}).dump();
}

std::vector<nlohmann::json> read_log(const fs::path& p) {
  std::vector<nlohmann::json> out;
  std::ifstream in(p);
  std::string line;
  while (std::getline(in, line)) out.push_back(nlohmann::json::parse(line));
  return out;
}

TEST(MaeTrainSmoke, LossFallsResumesAndExportMatchesRuntime) {
  const fs::path root = temp_dir("smoke");
  write_synthetic_workspace(root, 16);
  MaeTrainConfig cfg;
  cfg.model = tiny_config();
  cfg.train_dirs = {(root / "train").string()};
  cfg.data_dir = (root / "data").string();
  cfg.out_dir = (root / "out").string();
  cfg.batch = 8;
  cfg.threads = 1;
  cfg.cache_width = 96, cfg.cache_height = 72;
  cfg.schedule.epochs = 24;
  cfg.schedule.warmup_epochs = 2;
  cfg.schedule.base_lr = 0.1;  // lr 3e-3 at batch 8
  cfg.seed = 11;
  // Run 1: stop after 10 epochs (time limit 0 -> use max_steps on an epoch boundary).
  cfg.max_steps = 10 * 2;
  auto r1 = train_mae(cfg);
  ASSERT_TRUE(r1) << r1.error().message;
  auto log1 = read_log(root / "out" / "train_log.jsonl");
  ASSERT_EQ(log1.size(), 10u);
  // Run 2: resume to the end.
  cfg.max_steps = 0;
  cfg.resume = true;
  auto r2 = train_mae(cfg);
  ASSERT_TRUE(r2) << r2.error().message;
  auto log = read_log(root / "out" / "train_log.jsonl");
  ASSERT_EQ(log.size(), 24u);
  EXPECT_EQ(log.back()["epoch"], 24);
  EXPECT_EQ(log.back()["steps"], 48);
  const double first = log.front()["val_loss"], last = log.back()["val_loss"];
  std::printf("val loss: epoch 1 %.4f -> epoch 24 %.4f\n", first, last);
  EXPECT_LT(last, 0.6 * first);

  // A resumed run refuses a different model (a different --epochs is allowed).
  MaeTrainConfig other = cfg;
  other.model.enc_depth = 2;
  auto r3 = train_mae(other);
  ASSERT_FALSE(r3);
  EXPECT_NE(r3.error().message.find("differs"), std::string::npos) << r3.error().message;

  // The exported model loads in the runtime and matches libtorch's forward.
  const std::string model_dir = (root / "out" / "model").string();
  TorchMae ref(cfg.model, 1, MaeInit::kMae);
  {
    torch::serialize::InputArchive a;
    a.load_from((root / "out" / "checkpoint" / "model.pt").string());
    ref.load(a);
  }
  ref.eval();
  torch::NoGradGuard ng;
  torch::manual_seed(3);
  const torch::Tensor x = torch::randn({1, 3, 64, 64});
  const torch::Tensor want = ref.forward(x).contiguous();
  runtime::WorkerPoolConfig pc;
  pc.threads = 1;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  auto model = runtime::MaeModel::load(model_dir, **pool, {});
  ASSERT_TRUE(model) << model.error().message;
  std::memcpy((*model)->input(), x.data_ptr<float>(), x.numel() * sizeof(float));
  (*model)->run(1);
  const float* got = (*model)->output();
  const float* w = want.data_ptr<float>();
  double num = 0, den = 0;
  for (int64_t i = 0; i < want.numel(); ++i) {
    num += (got[i] - w[i]) * double(got[i] - w[i]);
    den += double(w[i]) * w[i];
  }
  EXPECT_LT(std::sqrt(num / den), 1e-5);

  // load_mae_weights reads the export back: a model seeded otherwise then computes ref's forward.
  TorchMae reread(cfg.model, 77, MaeInit::kMae);
  reread.eval();
  EXPECT_GT((reread.forward(x) - want).abs().max().item<float>(), 1e-3f);
  ASSERT_TRUE(load_mae_weights(reread, model_dir));
  EXPECT_EQ((reread.forward(x) - want).abs().max().item<float>(), 0.0f);
  // Another architecture is refused, naming the file and the tensor.
  MaeConfig wide = cfg.model;
  wide.dec_width = 32;
  TorchMae wide_model(wide, 1, MaeInit::kMae);
  auto refused = load_mae_weights(wide_model, model_dir);
  ASSERT_FALSE(refused);
  EXPECT_NE(refused.error().message.find("model.safetensors"), std::string::npos)
      << refused.error().message;
  EXPECT_NE(refused.error().message.find("expected"), std::string::npos) << refused.error().message;

  // --init-weights: a new run starts from the export, so its first epoch's validation loss is
  // near the trained run's last, far below a random start's first.
  MaeTrainConfig ft = cfg;
  ft.resume = false;
  ft.out_dir = (root / "ft").string();
  ft.init_weights = model_dir;
  ft.schedule.epochs = 1;
  ft.schedule.warmup_epochs = 0;
  ft.schedule.base_lr = 0.01;
  auto r4 = train_mae(ft);
  ASSERT_TRUE(r4) << r4.error().message;
  const auto ft_log = read_log(root / "ft" / "train_log.jsonl");
  ASSERT_EQ(ft_log.size(), 1u);
  const double ft_first = ft_log.front()["val_loss"];
  std::printf("fine-tune from the export: epoch 1 %.4f (trained run: %.4f)\n", ft_first, last);
  EXPECT_LT(ft_first, last + 0.25 * (first - last));
  ft.init_weights = (root / "missing").string();
  ft.out_dir = (root / "ft2").string();
  auto r5 = train_mae(ft);
  ASSERT_FALSE(r5);
  EXPECT_NE(r5.error().message.find("--init-weights"), std::string::npos) << r5.error().message;
  fs::remove_all(root);
}

TEST(MaeTrain, BadInputsGiveMessages) {
  const fs::path root = temp_dir("bad");
  MaeTrainConfig cfg;
  cfg.model = tiny_config();
  cfg.train_dirs = {(root / "missing").string()};
  cfg.out_dir = (root / "out").string();
  auto r = train_mae(cfg);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("missing"), std::string::npos) << r.error().message;
  write_synthetic_workspace(root, 2);
  cfg.train_dirs = {(root / "train").string()};
  cfg.data_dir = (root / "nodata").string();
  r = train_mae(cfg);
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find("objects.json"), std::string::npos) << r.error().message;
  fs::remove_all(root);
}

}  // namespace
}  // namespace anomnovic::training
