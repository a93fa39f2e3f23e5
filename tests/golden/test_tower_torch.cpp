// ClipTower against the libtorch reference (training/torch_clip.hpp: torch ops only) at real
// widths, on seeded random weights written by export_tower and read back by ClipTower::load:
//   - SigLIP ViT-B/16 (timm trunk + MAP head, NOVIC ta4 shapes): 224 px, width 768, 12 heads,
//     mlp 3072, LN eps 1e-6, exact GELU; a 2-layer slice, batch 2 (best ISA and scalar).
//   - DFN5B ViT-H/14-378 (open_clip): 378 px, patch 14 (730 tokens), width 1280, 16 heads,
//     mlp 5120, embed 1024, QuickGELU; a 2-layer slice, batch 1 (best ISA).
//   - open_clip ViT-B/16: 224 px, width 768, all 12 layers, embed 512, exact GELU, batch 1.
// Every stage is compared: the input of block 0, each block's output, the final norm, the
// pooled vector and the L2-normalised embedding. Plus, for the timm tower: batch == one at a
// time bit for bit, no heap allocation in run(), and the config/weights errors.
#include <gtest/gtest.h>
#include <torch/torch.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>

#include "alloc_counter.hpp"
#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/training/torch_clip.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;
using runtime::ClipTowerArch;
using runtime::ClipTowerConfig;

struct Diff {
  double rel_l2, max_abs;
};

Diff compare(const float* got, const torch::Tensor& want_t) {
  const torch::Tensor w = want_t.contiguous();
  const float* want = w.data_ptr<float>();
  double err = 0, norm = 0, max_abs = 0;
  for (int64_t i = 0; i < w.numel(); ++i) {
    const double d = static_cast<double>(got[i]) - want[i];
    err += d * d;
    norm += static_cast<double>(want[i]) * want[i];
    max_abs = std::max(max_abs, std::fabs(d));
  }
  return {std::sqrt(err / std::max(norm, 1e-300)), max_abs};
}

ClipTowerConfig siglip_b16(int layers) {
  ClipTowerConfig c;
  c.arch = ClipTowerArch::kTimmMap;
  c.image_size = 224;
  c.patch_size = 16;
  c.width = 768;
  c.layers = layers;
  c.head_width = 64;
  c.embed_dim = 768;
  c.layer_norm_eps = 1e-6;
  c.input_mean = {0.5f, 0.5f, 0.5f};
  c.input_std = {0.5f, 0.5f, 0.5f};
  return c;
}

// SigLIP SO400M/14 (NOVIC yb3): 16 heads of 72, MLP int(1152 * 3.7362) = 4304, 256 tokens.
ClipTowerConfig siglip_so400m(int layers) {
  ClipTowerConfig c = siglip_b16(layers);
  c.patch_size = 14;
  c.width = 1152;
  c.head_width = 72;
  c.mlp_ratio = 3.7362;
  c.embed_dim = 1152;
  return c;
}

ClipTowerConfig vit_h14_378(int layers) {
  ClipTowerConfig c;
  c.image_size = 378;
  c.patch_size = 14;
  c.width = 1280;
  c.layers = layers;
  c.head_width = 80;
  c.embed_dim = 1024;
  c.quick_gelu = true;
  return c;
}

ClipTowerConfig vit_b16(int layers) {
  ClipTowerConfig c;  // defaults: 224 / 16 / 768 / head 64 / embed 512, exact GELU
  c.layers = layers;
  return c;
}

std::string temp_dir(const std::string& tag) {
  return (fs::temp_directory_path() / ("anomnovic_tower_" + tag + "_" + std::to_string(getpid())))
      .string();
}

// Bound: fp32 with different summation orders. A dot product of length K carries a relative
// error ~ sqrt(K) 2^-24 (~4e-6 at K = 5120); layer norms and residual blocks pass it on without
// much growth. Measured (see the printout): <= ~2e-6 on every stage. 1e-4 is far above that and
// far below a real bug (a wrong GELU, a missed bias, a wrong head split: >= 1e-3).
constexpr double kTol = 1e-4;

void check_tower(const std::string& tag, const ClipTowerConfig& cfg, int batch, kernels::Isa isa,
                 std::uint64_t seed) {
  torch::set_num_threads(1);
  torch::NoGradGuard no_grad;
  const std::string dir = temp_dir(tag);
  fs::remove_all(dir);
  const training::TowerWeights w = training::random_tower_weights(cfg, seed);
  ASSERT_TRUE(training::export_tower(cfg, w, dir));
  auto gen = at::detail::createCPUGenerator(seed + 1);
  const torch::Tensor x = torch::randn({batch, 3, cfg.image_size, cfg.image_size}, gen);
  training::TowerTaps taps;
  const torch::Tensor want = training::torch_tower_forward(cfg, w, x, &taps);

  runtime::WorkerPoolConfig pc;
  pc.threads = 1;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  runtime::ClipTowerOptions o;
  o.isa = isa;
  o.max_batch = batch;
  o.debug_taps = true;
  auto tower = runtime::ClipTower::load(dir, **pool, o);
  fs::remove_all(dir);
  ASSERT_TRUE(tower) << tower.error().message;
  runtime::ClipTower& t = **tower;
  ASSERT_EQ(t.config().arch, cfg.arch);
  ASSERT_EQ(t.config().tokens(), taps.before_blocks.size(1));
  std::memcpy(t.input(), x.contiguous().data_ptr<float>(), x.numel() * sizeof(float));
  t.run(batch);

  auto expect = [&](const char* stage, const float* got, const torch::Tensor& ref) {
    ASSERT_NE(got, nullptr) << stage;
    const Diff d = compare(got, ref);
    std::printf("%s %s %-16s rel L2 %.2e  max |d| %.2e\n", tag.c_str(), kernels::to_string(isa),
                stage, d.rel_l2, d.max_abs);
    EXPECT_LT(d.rel_l2, kTol) << tag << " " << stage;
  };
  expect("before_blocks", t.after_ln_pre(), taps.before_blocks);
  for (int i = 0; i < cfg.layers; ++i)
    expect(("block" + std::to_string(i)).c_str(), t.block_out(i), taps.blocks[i]);
  expect("tokens_last", t.tokens_after_last_block(), taps.blocks.back());
  expect("final_norm", t.after_ln_post(), taps.final_norm);
  expect("pooled", t.pooled(), taps.pooled);
  expect("embedding", t.output(), want);
  // The embedding is unit length and not degenerate (different crops, different embeddings).
  for (int b = 0; b < batch; ++b) {
    double ss = 0;
    for (int j = 0; j < cfg.embed_dim; ++j) {
      const double v = t.output()[static_cast<std::size_t>(b) * cfg.embed_dim + j];
      ss += v * v;
    }
    EXPECT_NEAR(std::sqrt(ss), 1.0, 1e-5);
  }
  // The tolerance discriminates: the reference with the other activation is far off.
  ClipTowerConfig other = cfg;
  other.quick_gelu = !cfg.quick_gelu;
  const Diff wrong = compare(t.output(), training::torch_tower_forward(other, w, x));
  std::printf("%s %s %-16s rel L2 %.2e (other activation in the reference)\n", tag.c_str(),
              kernels::to_string(isa), "embedding", wrong.rel_l2);
  EXPECT_GT(wrong.rel_l2, 10 * kTol);
  if (batch > 1) {
    double cos = 0;
    for (int j = 0; j < cfg.embed_dim; ++j) cos += t.output()[j] * t.output()[cfg.embed_dim + j];
    EXPECT_LT(cos, 0.999) << "two random crops gave (almost) the same embedding";
  }
}

TEST(TowerTorchGolden, SiglipB16TwoLayerSliceBatch2) {
  check_tower("siglip_b16", siglip_b16(2), 2, kernels::best_isa(), 1601);
}

TEST(TowerTorchGolden, SiglipB16TwoLayerSliceScalar) {
  check_tower("siglip_b16", siglip_b16(2), 1, kernels::Isa::kScalar, 1602);
}

TEST(TowerTorchGolden, SiglipSo400mTwoLayerSlice) {
  ASSERT_EQ(siglip_so400m(2).mlp_width(), 4304);
  check_tower("siglip_so400m", siglip_so400m(2), 1, kernels::best_isa(), 1701);
}

TEST(TowerTorchGolden, DfnVitH14At378TwoLayerSlice) {
  check_tower("vit_h14_378", vit_h14_378(2), 1, kernels::best_isa(), 1401);
}

TEST(TowerTorchGolden, OpenClipVitB16FullDepth) {
  check_tower("vit_b16", vit_b16(12), 1, kernels::best_isa(), 1201);
}

// ---- SigLIP config / weight errors ----------------------------------------------------------

class SiglipErrors : public ::testing::Test {
 protected:
  void SetUp() override {
    cfg_ = siglip_b16(1);
    cfg_.image_size = 32;
    cfg_.width = 64;
    cfg_.embed_dim = 64;
    cfg_.head_width = 32;
    dir_ = temp_dir("siglip_err");
    fs::remove_all(dir_);
    w_ = training::random_tower_weights(cfg_, 5);
    ASSERT_TRUE(training::export_tower(cfg_, w_, dir_));
    auto pool = runtime::WorkerPool::create(runtime::WorkerPoolConfig{});
    ASSERT_TRUE(pool);
    pool_ = std::move(*pool);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string load_error() {
    auto t = runtime::ClipTower::load(dir_, *pool_, runtime::ClipTowerOptions{});
    return t ? std::string() : t.error().message;
  }
  void edit_config(const std::string& from, const std::string& to) {
    std::ifstream in(dir_ + "/config.json");
    std::string s((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    const auto pos = s.find(from);
    ASSERT_NE(pos, std::string::npos) << from << " not in " << s;
    s.replace(pos, from.size(), to);
    std::ofstream(dir_ + "/config.json", std::ios::trunc) << s;
  }
  void write_weights(const training::TowerWeights& w) {
    std::vector<runtime::TensorWrite> writes;
    for (const auto& [name, t] : w)
      writes.push_back({name, runtime::DType::kF32,
                        std::vector<std::int64_t>(t.sizes().begin(), t.sizes().end()),
                        t.data_ptr()});
    ASSERT_TRUE(runtime::write_safetensors(dir_ + "/visual.safetensors", writes));
  }
  ClipTowerConfig cfg_;
  std::string dir_;
  training::TowerWeights w_;
  std::unique_ptr<runtime::WorkerPool> pool_;
};

TEST_F(SiglipErrors, TheExportedDirectoryLoads) {
  EXPECT_EQ(load_error(), "");
  auto c = runtime::parse_clip_tower_config(dir_ + "/config.json");
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_EQ(c->arch, ClipTowerArch::kTimmMap);
  EXPECT_EQ(c->tokens(), 4);
  EXPECT_DOUBLE_EQ(c->layer_norm_eps, 1e-6);
  EXPECT_FLOAT_EQ(c->input_mean[0], 0.5f);
}

// The MAP tower without taps (the production graph): 3 crops in one run equal each crop run
// alone, bit for bit, on 2 threads, and run() makes no heap allocation.
TEST_F(SiglipErrors, BatchEqualsOneAtATimeAndNoAllocation) {
  runtime::WorkerPoolConfig pc;
  pc.threads = 2;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  auto m = runtime::ClipTower::load(dir_, **pool, {.isa = kernels::best_isa(), .max_batch = 3});
  ASSERT_TRUE(m) << m.error().message;
  runtime::ClipTower& t = **m;
  const std::size_t in = t.input_floats_per_item();
  const int F = t.config().embed_dim;
  std::vector<float> x(in * 3);
  for (std::size_t i = 0; i < x.size(); ++i) x[i] = std::sin(0.37 * static_cast<double>(i));
  std::memcpy(t.input(), x.data(), sizeof(float) * x.size());
  {
    anomnovic::testing::AllocCounter counter;
    t.run(3);
    EXPECT_EQ(counter.allocations(), 0u);
  }
  const std::vector<float> batched(t.output(), t.output() + 3 * F);
  for (int i = 0; i < 3; ++i) {
    std::memcpy(t.input(), x.data() + in * i, sizeof(float) * in);
    anomnovic::testing::AllocCounter counter;
    t.run(1);
    EXPECT_EQ(counter.allocations(), 0u);
    EXPECT_EQ(std::memcmp(t.output(), batched.data() + static_cast<std::size_t>(F) * i,
                          sizeof(float) * F),
              0)
        << "item " << i;
  }
}

TEST_F(SiglipErrors, WrongPoolIsNamed) {
  edit_config("\"map\"", "\"avg\"");
  EXPECT_NE(load_error().find("vision_cfg.timm_pool"), std::string::npos) << load_error();
}

TEST_F(SiglipErrors, MissingProjFieldIsNamed) {
  edit_config("\"timm_proj\": \"none\"", "\"timm_model_pretrained\": false");
  EXPECT_NE(load_error().find("vision_cfg.timm_proj"), std::string::npos) << load_error();
}

TEST_F(SiglipErrors, EmbedDimOtherThanWidthIsNamed) {
  edit_config("\"embed_dim\": 64", "\"embed_dim\": 32");
  EXPECT_NE(load_error().find("embed_dim"), std::string::npos) << load_error();
}

TEST_F(SiglipErrors, QuickGeluIsRefused) {
  edit_config("\"quick_gelu\": false", "\"quick_gelu\": true");
  EXPECT_NE(load_error().find("quick_gelu"), std::string::npos) << load_error();
}

TEST_F(SiglipErrors, MissingTensorIsNamed) {
  training::TowerWeights w = w_;
  w.erase("visual.trunk.attn_pool.latent");
  write_weights(w);
  EXPECT_NE(load_error().find("visual.trunk.attn_pool.latent"), std::string::npos) << load_error();
}

TEST_F(SiglipErrors, ExtraTensorIsNamed) {
  training::TowerWeights w = w_;
  w.emplace("visual.trunk.cls_token", torch::zeros({1, 1, 64}));
  write_weights(w);
  EXPECT_NE(load_error().find("visual.trunk.cls_token"), std::string::npos) << load_error();
}

TEST_F(SiglipErrors, WrongShapeIsNamed) {
  training::TowerWeights w = w_;
  w["visual.trunk.attn_pool.kv.weight"] = torch::zeros({64, 64});
  write_weights(w);
  EXPECT_NE(load_error().find("visual.trunk.attn_pool.kv.weight"), std::string::npos)
      << load_error();
}

}  // namespace
}  // namespace anomnovic
