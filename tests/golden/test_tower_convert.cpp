// tools/convert_tower.py end to end. tests/support/make_tower_checkpoints.py (python + torch)
// writes random checkpoints in the layouts the converter reads (a bare timm SigLIP state dict,
// a full open_clip training checkpoint with `module.` keys and text-tower tensors, an F16
// safetensors file) and, for each, the expected tensors under the runtime's names. The converted
// directory must hold exactly those tensors, and ClipTower on it must give the libtorch
// reference forward (training/torch_clip.hpp) of the original weights. Broken checkpoints are
// refused with a message naming the key, and nothing is written. Needs a python3 that imports
// torch (found at configure time), skips otherwise.
#include <gtest/gtest.h>
#include <torch/torch.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <string>

#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/training/torch_clip.hpp"
#include "run_command.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;
using testing::RunResult;

class TowerConvertTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0) return;
    dir_ = (fs::temp_directory_path() / ("anomnovic_tower_convert_" + std::to_string(getpid())))
               .string();
    fs::remove_all(dir_);
    const RunResult r = testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " " +
                                             ANOMNOVIC_MAKE_CHECKPOINTS + " " + dir_);
    made_ = r.exit_code == 0;
    made_output_ = r.output;
  }
  static void TearDownTestSuite() {
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  void SetUp() override {
    if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0) {
      GTEST_SKIP() << "no python3 with torch found at configure time (apt-get install "
                      "python3-torch, then re-run cmake)";
    }
    ASSERT_TRUE(made_) << made_output_;
  }
  static RunResult convert(const std::string& args) {
    return testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " " +
                                ANOMNOVIC_CONVERTER_PATH + " " + args);
  }

  // Converts `input`, then checks the tensors against `ref` and the tower against libtorch.
  void check(const std::string& input, const std::string& flags, const std::string& ref,
             runtime::ClipTowerArch arch, int embed_dim) {
    const std::string out = dir_ + "/out_" + input;
    const RunResult r = convert(dir_ + "/" + input + " --out " + out + " " + flags);
    ASSERT_EQ(r.exit_code, 0) << r.output;
    auto cfg = runtime::parse_clip_tower_config(out + "/config.json");
    ASSERT_TRUE(cfg) << cfg.error().message;
    EXPECT_EQ(cfg->arch, arch);
    EXPECT_EQ(cfg->embed_dim, embed_dim);

    auto ref_st = runtime::SafeTensors::open(dir_ + "/" + ref);
    ASSERT_TRUE(ref_st) << ref_st.error().message;
    auto want_w = training::load_tower_weights(*cfg, *ref_st);
    ASSERT_TRUE(want_w) << want_w.error().message;
    auto got_st = runtime::SafeTensors::open(out + "/visual.safetensors");
    ASSERT_TRUE(got_st) << got_st.error().message;
    auto got_w = training::load_tower_weights(*cfg, *got_st);
    ASSERT_TRUE(got_w) << got_w.error().message;
    EXPECT_EQ(got_st->tensors().size(), want_w->size()) << "extra tensors in the output";
    for (const auto& [name, t] : *want_w)
      EXPECT_TRUE(torch::equal(got_w->at(name), t)) << name << " differs";

    torch::set_num_threads(1);
    torch::NoGradGuard no_grad;
    auto gen = at::detail::createCPUGenerator(77);
    const torch::Tensor x = torch::randn({2, 3, cfg->image_size, cfg->image_size}, gen);
    training::TowerTaps taps;
    const torch::Tensor want = training::torch_tower_forward(*cfg, *want_w, x, &taps);

    auto pool = runtime::WorkerPool::create(runtime::WorkerPoolConfig{});
    ASSERT_TRUE(pool);
    runtime::ClipTowerOptions o;
    o.isa = kernels::best_isa();
    o.max_batch = 2;
    auto tower = runtime::ClipTower::load(out, **pool, o);
    ASSERT_TRUE(tower) << tower.error().message;
    std::memcpy((*tower)->input(), x.contiguous().data_ptr<float>(), x.numel() * sizeof(float));
    (*tower)->run(2);
    const float* got = (*tower)->output();
    const float* w = want.contiguous().data_ptr<float>();
    double err = 0, norm = 0;
    for (int64_t i = 0; i < want.numel(); ++i) {
      err += (static_cast<double>(got[i]) - w[i]) * (static_cast<double>(got[i]) - w[i]);
      norm += static_cast<double>(w[i]) * w[i];
    }
    const double rel = std::sqrt(err / norm);
    std::printf("%s: converted tower vs libtorch on the original weights: rel L2 %.2e\n",
                input.c_str(), rel);
    // As test_tower_torch: fp32 summation-order differences are ~1e-6.
    EXPECT_LT(rel, 1e-4);
  }

  void expect_refused(const std::string& input, const std::string& flags,
                      const std::string& named) {
    const std::string out = dir_ + "/refused_" + input;
    const RunResult r = convert(dir_ + "/" + input + " --out " + out + " " + flags);
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_NE(r.output.find(named), std::string::npos) << r.output;
    EXPECT_FALSE(fs::exists(out)) << "something was written on error";
  }

  static std::string dir_;
  static bool made_;
  static std::string made_output_;
};
std::string TowerConvertTest::dir_;
bool TowerConvertTest::made_ = false;
std::string TowerConvertTest::made_output_;

TEST_F(TowerConvertTest, BareTimmSiglipStateDict) {
  check("timm.pt", "", "timm_ref.safetensors", runtime::ClipTowerArch::kTimmMap, 192);
}

TEST_F(TowerConvertTest, FullOpenClipCheckpointWithTextTower) {
  check("openclip.pt", "--act quick_gelu --head-width 80", "openclip_ref.safetensors",
        runtime::ClipTowerArch::kOpenClip, 96);
}

TEST_F(TowerConvertTest, OpenClipF16Safetensors) {
  check("openclip_f16.safetensors", "--act gelu --head-width 80", "openclip_f16_ref.safetensors",
        runtime::ClipTowerArch::kOpenClip, 96);
}

TEST_F(TowerConvertTest, UnknownTensorIsRefused) {
  expect_refused("bad_extra.pt", "", "head.weight");
}

TEST_F(TowerConvertTest, MissingTensorIsRefused) {
  expect_refused("bad_missing.pt", "--act gelu --head-width 80", "visual.ln_post.bias");
}

TEST_F(TowerConvertTest, UnknownTopLevelKeyIsRefused) {
  expect_refused("bad_top.pt", "--act gelu --head-width 80", "'foo'");
}

TEST_F(TowerConvertTest, OpenClipWithoutActivationIsRefused) {
  expect_refused("openclip.pt", "--head-width 80", "--act");
}

TEST_F(TowerConvertTest, QuickGeluForTimmIsRefused) {
  expect_refused("timm.pt", "--act quick_gelu", "exact GELU");
}

}  // namespace
}  // namespace anomnovic
