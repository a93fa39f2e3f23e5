// Golden tests of ClipTower against the open_clip v2.23.0 VisionTransformer fixtures
// (fixtures/README.md §3): every stage's activations, pooled and normalised embeddings, on the
// best ISA and the scalar ISA; batch == one-at-a-time bit for bit; no heap allocation in run();
// weight errors name the tensor.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/runtime/npy.hpp"

namespace {

using anomnovic::kernels::Isa;
using anomnovic::runtime::ClipTower;
using anomnovic::runtime::NpyArray;
namespace rt = anomnovic::runtime;
namespace fs = std::filesystem;

const std::string kDir = ANOMNOVIC_CLIP_VIT_FIXTURE_DIR;
const char* const kCases[] = {"gelu", "quickgelu", "grid14"};

// fp32 against the fp32 upstream forward (README tolerance advice: atol 1e-4, rtol 1e-4). The
// float64 rerun differs from the fp32 fixture by < 1e-6 on pooled and ~4e-6 on tokens, so this
// leaves room for our different (fixed) summation order, and is ~100x below the value scale
// (|tokens| up to ~4, |pooled| up to ~2.4): a wrong op, weight or layout fails it.
constexpr double kAtol = 1e-4;
constexpr double kRtol = 1e-4;

#define SKIP_IF_NO_FIXTURES()                                                         \
  if (!fs::is_directory(kDir)) {                                                      \
    GTEST_SKIP() << "fixture directory missing: " << kDir                             \
                 << " (expected ../shared/fixtures/clip-vit next to the repository)"; \
  }

std::unique_ptr<rt::WorkerPool> make_pool(int threads) {
  rt::WorkerPoolConfig pc;
  pc.threads = threads;
  auto p = rt::WorkerPool::create(pc);
  EXPECT_TRUE(p);
  return std::move(*p);
}

NpyArray load_npy(const std::string& path) {
  auto a = rt::read_npy_f32(path);
  EXPECT_TRUE(a) << (a ? "" : a.error().message);
  return a ? std::move(*a) : NpyArray{};
}

// Compares n floats; reports the first few mismatches and the max abs error.
void expect_close(const std::string& what, const float* got, const std::vector<float>& want,
                  std::size_t n) {
  ASSERT_EQ(want.size(), n) << what << ": size";
  double max_abs = 0;
  int bad = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const double e = std::fabs(static_cast<double>(got[i]) - want[i]);
    max_abs = std::max(max_abs, e);
    if (!(e <= kAtol + kRtol * std::fabs(want[i]))) {
      if (++bad <= 5)
        ADD_FAILURE() << what << "[" << i << "]: got " << got[i] << " want " << want[i];
    }
  }
  std::printf("  %-24s max |d| %.3g over %zu values\n", what.c_str(), max_abs, n);
  EXPECT_EQ(bad, 0) << what << ": " << bad << " of " << n << " out of tolerance, max |d| "
                    << max_abs;
}

struct Case {
  std::string dir;
  NpyArray inputs;
  int n = 0;
};

Case load_case(const std::string& name) {
  Case c;
  c.dir = kDir + "/" + name;
  c.inputs = load_npy(c.dir + "/inputs.npy");
  c.n = c.inputs.shape.empty() ? 0 : static_cast<int>(c.inputs.shape[0]);
  return c;
}

class ClipTowerGolden : public ::testing::TestWithParam<std::tuple<const char*, Isa>> {};

TEST_P(ClipTowerGolden, EveryStageMatchesUpstream) {
  SKIP_IF_NO_FIXTURES();
  const auto [name, isa] = GetParam();
  if (!anomnovic::kernels::isa_supported(isa)) GTEST_SKIP() << "ISA not supported here";
  Case c = load_case(name);
  ASSERT_GT(c.n, 0);
  auto pool = make_pool(2);
  auto m = ClipTower::load(c.dir, *pool, {.isa = isa, .max_batch = c.n, .debug_taps = true});
  ASSERT_TRUE(m) << m.error().message;
  ClipTower& tw = **m;
  const auto& cfg = tw.config();
  ASSERT_EQ(c.inputs.shape, (std::vector<std::int64_t>{c.n, 3, cfg.image_size, cfg.image_size}));
  std::memcpy(tw.input(), c.inputs.data.data(), sizeof(float) * c.inputs.data.size());
  tw.run(c.n);

  const std::size_t tok = static_cast<std::size_t>(c.n) * cfg.tokens() * cfg.width;
  const std::size_t emb = static_cast<std::size_t>(c.n) * cfg.embed_dim;
  expect_close("after_ln_pre", tw.after_ln_pre(), load_npy(c.dir + "/after_ln_pre.npy").data, tok);
  for (int i = 0; i < cfg.layers; ++i) {
    const std::string f = "block" + std::to_string(i) + "_out";
    expect_close(f, tw.block_out(i), load_npy(c.dir + "/" + f + ".npy").data, tok);
  }
  expect_close("tokens_after_last_block", tw.tokens_after_last_block(),
               load_npy(c.dir + "/tokens_after_last_block.npy").data, tok);
  expect_close("after_ln_post", tw.after_ln_post(), load_npy(c.dir + "/after_ln_post.npy").data,
               tok);
  expect_close("pooled", tw.pooled(), load_npy(c.dir + "/pooled.npy").data, emb);
  expect_close("pooled_normalized", tw.output(), load_npy(c.dir + "/pooled_normalized.npy").data,
               emb);
}

std::string case_name(const ::testing::TestParamInfo<std::tuple<const char*, Isa>>& info) {
  return std::string(std::get<0>(info.param)) + "_" +
         (std::get<1>(info.param) == Isa::kScalar ? "scalar" : "best");
}

INSTANTIATE_TEST_SUITE_P(Cases, ClipTowerGolden,
                         ::testing::Combine(::testing::ValuesIn(kCases),
                                            ::testing::Values(anomnovic::kernels::best_isa(),
                                                              Isa::kScalar)),
                         case_name);

// All fixture images in one run equal each image run alone (batch 1 in slot 0), bit for bit,
// and run() makes no heap allocation. Without taps, so the production graph is the one checked.
TEST(ClipTower, BatchEqualsOneAtATimeAndNoAllocation) {
  SKIP_IF_NO_FIXTURES();
  for (const char* name : kCases) {
    SCOPED_TRACE(name);
    Case c = load_case(name);
    ASSERT_GT(c.n, 1);
    auto pool = make_pool(2);
    auto m =
        ClipTower::load(c.dir, *pool, {.isa = anomnovic::kernels::best_isa(), .max_batch = c.n});
    ASSERT_TRUE(m) << m.error().message;
    ClipTower& tw = **m;
    EXPECT_EQ(tw.after_ln_pre(), nullptr);
    const std::size_t in = tw.input_floats_per_item();
    const int F = tw.config().embed_dim;
    std::memcpy(tw.input(), c.inputs.data.data(), sizeof(float) * in * c.n);
    {
      anomnovic::testing::AllocCounter counter;
      tw.run(c.n);
      EXPECT_EQ(counter.allocations(), 0u);
    }
    const std::vector<float> batched(tw.output(), tw.output() + static_cast<std::size_t>(c.n) * F);
    for (int i = 0; i < c.n; ++i) {
      std::memcpy(tw.input(), c.inputs.data.data() + in * i, sizeof(float) * in);
      anomnovic::testing::AllocCounter counter;
      tw.run(1);
      EXPECT_EQ(counter.allocations(), 0u);
      EXPECT_EQ(std::memcmp(tw.output(), batched.data() + static_cast<std::size_t>(F) * i,
                            sizeof(float) * F),
                0)
          << "item " << i;
    }
  }
}

// Writes a copy of the gelu case's model directory with one tensor dropped or reshaped.
struct BadModel {
  std::string dir;
  explicit BadModel(const std::string& tag) {
    dir = (fs::temp_directory_path() /
           ("anomnovic_clip_tower_" + tag + "_" +
            std::to_string(::testing::UnitTest::GetInstance()->random_seed())))
              .string();
    fs::create_directories(dir);
    fs::copy_file(kDir + "/gelu/config.json", dir + "/config.json",
                  fs::copy_options::overwrite_existing);
  }
  ~BadModel() {
    std::error_code ec;
    fs::remove_all(dir, ec);
  }
};

rt::Result write_modified(const std::string& out, const std::string& drop,
                          const std::string& reshape) {
  auto st = rt::SafeTensors::open(kDir + "/gelu/visual.safetensors");
  if (!st) return st.error();
  std::vector<rt::TensorWrite> tw;
  for (const rt::TensorInfo& t : st->tensors()) {
    if (t.name == drop) continue;
    rt::TensorWrite w{t.name, t.dtype, t.shape, st->bytes(t).data()};
    if (t.name == reshape) {  // same bytes, flattened: a wrong shape
      w.shape = {t.numel()};
    }
    tw.push_back(w);
  }
  return rt::write_safetensors(out, tw);
}

TEST(ClipTower, MissingOrMisshapenTensorNamesTheTensor) {
  SKIP_IF_NO_FIXTURES();
  auto pool = make_pool(1);
  {
    BadModel bad("missing");
    const std::string victim = "visual.transformer.resblocks.1.attn.in_proj_bias";
    ASSERT_TRUE(write_modified(bad.dir + "/visual.safetensors", victim, ""));
    auto m = ClipTower::load(bad.dir, *pool, {});
    ASSERT_FALSE(m);
    EXPECT_NE(m.error().message.find(victim), std::string::npos) << m.error().message;
    EXPECT_NE(m.error().message.find("missing"), std::string::npos) << m.error().message;
  }
  {
    BadModel bad("shape");
    const std::string victim = "visual.proj";
    ASSERT_TRUE(write_modified(bad.dir + "/visual.safetensors", "", victim));
    auto m = ClipTower::load(bad.dir, *pool, {});
    ASSERT_FALSE(m);
    EXPECT_NE(m.error().message.find(victim), std::string::npos) << m.error().message;
  }
  {  // a config whose width disagrees with the weights: the first tensor checked is named
    BadModel bad("width");
    auto cfg = rt::parse_clip_tower_config(bad.dir + "/config.json");
    ASSERT_TRUE(cfg) << cfg.error().message;
    ASSERT_TRUE(write_modified(bad.dir + "/visual.safetensors", "", ""));
    auto st = rt::SafeTensors::open(bad.dir + "/visual.safetensors");
    ASSERT_TRUE(st);
    rt::ClipTowerConfig wrong = *cfg;
    wrong.width += wrong.head_width;
    auto m = ClipTower::build(wrong, *st, *pool, {});
    ASSERT_FALSE(m);
    EXPECT_NE(m.error().message.find("visual."), std::string::npos) << m.error().message;
  }
}

TEST(ClipTower, ConfigErrorsNameTheField) {
  SKIP_IF_NO_FIXTURES();
  BadModel bad("config");
  auto write = [&](const std::string& text) {
    FILE* f = std::fopen((bad.dir + "/config.json").c_str(), "wb");
    ASSERT_NE(f, nullptr);
    std::fputs(text.c_str(), f);
    std::fclose(f);
  };
  write(R"({"vision_cfg": {"image_size": 64, "patch_size": 16, "width": 96, "layers": 2},
            "embed_dim": 48, "heads": 3})");
  auto c = rt::parse_clip_tower_config(bad.dir + "/config.json");
  ASSERT_FALSE(c);  // width 96 / head_width 64 (default) is not an integer -> head_width error
  EXPECT_NE(c.error().message.find("head_width"), std::string::npos) << c.error().message;
  write(R"({"vision_cfg": {"image_size": 64, "patch_size": 16, "width": 96, "layers": 2,
            "head_width": 24}, "embed_dim": 48, "heads": 3})");
  c = rt::parse_clip_tower_config(bad.dir + "/config.json");
  ASSERT_FALSE(c);
  EXPECT_NE(c.error().message.find("heads"), std::string::npos) << c.error().message;
  write(R"({"vision_cfg": {"image_size": 64, "patch_size": 16, "width": 96, "layers": 2,
            "head_width": 24, "attentional_pool": true}, "embed_dim": 48})");
  c = rt::parse_clip_tower_config(bad.dir + "/config.json");
  ASSERT_FALSE(c);
  EXPECT_NE(c.error().message.find("attentional_pool"), std::string::npos) << c.error().message;
  write(R"({"vision_cfg": {"image_size": 64, "patch_size": 16, "width": 96, "layers": 2,
            "head_width": 24}, "embed_dim": 48, "quick_gelu": true})");
  c = rt::parse_clip_tower_config(bad.dir + "/config.json");
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_TRUE(c->quick_gelu);
  EXPECT_EQ(c->heads(), 4);
  EXPECT_EQ(c->tokens(), 17);
  EXPECT_EQ(c->mlp_width(), 384);
}

}  // namespace

namespace {

// A random tower with more than 256 tokens (two attention query blocks per head) and GEMM row
// counts that are not multiples of any tile: batch == one at a time bit for bit, and the best
// ISA agrees with the scalar ISA (independent kernels; 1e-4 as for the fixtures).
TEST(ClipTower, RandomLargeGridBatchAndIsaAgreement) {
  rt::ClipTowerConfig c;
  c.image_size = 272;  // 17 x 17 patches + class = 290 tokens
  c.patch_size = 16;
  c.width = 32;
  c.head_width = 16;
  c.layers = 1;
  c.mlp_ratio = 2.0;
  c.embed_dim = 8;
  c.quick_gelu = true;
  std::mt19937 rng(4242);
  std::normal_distribution<float> nd(0.0f, 0.2f);
  const auto specs = rt::clip_tower_tensor_specs(c);
  std::vector<std::vector<float>> data;
  std::vector<rt::TensorWrite> tw;
  for (const auto& s : specs) {
    std::size_t n = 1;
    for (auto d : s.shape) n *= static_cast<std::size_t>(d);
    std::vector<float> v(n);
    const bool ln_w =
        s.name.find("ln_") != std::string::npos && s.name.find(".weight") != std::string::npos;
    for (auto& x : v) x = (ln_w ? 1.0f : 0.0f) + nd(rng);
    data.push_back(std::move(v));
  }
  for (std::size_t i = 0; i < specs.size(); ++i) {
    tw.push_back({specs[i].name, rt::DType::kF32, specs[i].shape, data[i].data()});
  }
  const fs::path path = fs::temp_directory_path() / "anomnovic_test_clip_tower_random.safetensors";
  ASSERT_TRUE(rt::write_safetensors(path.string(), tw));
  auto st = rt::SafeTensors::open(path.string());
  ASSERT_TRUE(st) << st.error().message;
  auto pool = make_pool(2);
  const int B = 3;
  auto best =
      ClipTower::build(c, *st, *pool, {.isa = anomnovic::kernels::best_isa(), .max_batch = B});
  auto scalar = ClipTower::build(c, *st, *pool, {.isa = Isa::kScalar, .max_batch = B});
  ASSERT_TRUE(best) << best.error().message;
  ASSERT_TRUE(scalar) << scalar.error().message;
  const std::size_t in = (*best)->input_floats_per_item();
  std::vector<float> images(in * B);
  std::normal_distribution<float> px(0.0f, 1.0f);
  for (auto& x : images) x = px(rng);
  std::memcpy((*best)->input(), images.data(), sizeof(float) * images.size());
  std::memcpy((*scalar)->input(), images.data(), sizeof(float) * images.size());
  (*best)->run(B);
  (*scalar)->run(B);
  const std::size_t F = static_cast<std::size_t>(c.embed_dim);
  const std::vector<float> batched((*best)->output(), (*best)->output() + F * B);
  expect_close("best vs scalar", (*best)->output(),
               std::vector<float>((*scalar)->output(), (*scalar)->output() + F * B), F * B);
  for (int i = 0; i < B; ++i) {
    std::memcpy((*best)->input(), images.data() + in * i, sizeof(float) * in);
    (*best)->run(1);
    EXPECT_EQ(std::memcmp((*best)->output(), batched.data() + F * i, sizeof(float) * F), 0)
        << "item " << i;
  }
  fs::remove(path);
}

}  // namespace
