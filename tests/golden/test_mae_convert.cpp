// tools/convert_mae_checkpoint.py end to end: a facebookresearch-style training checkpoint of
// the paper-size MAE with random weights ({'model': state_dict, 'optimizer', 'epoch'}, written by
// torch::pickle_save, which torch.load reads) is converted to a model directory; MaeModel on it
// must give libtorch's forward of the original weights (fp32 tolerance), and the converter must
// refuse an unrecognised state-dict key, writing nothing. Needs a python3 that imports torch
// (Debian python3-torch; found at configure time), skips otherwise.
#include <gtest/gtest.h>
#include <torch/serialize.h>
#include <torch/torch.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>

#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/training/torch_mae.hpp"
#include "run_command.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

using testing::RunResult;

RunResult run_python(const std::string& args) {
  return testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " " + args);
}

RunResult run_converter(const std::string& args) {
  return run_python(std::string(ANOMNOVIC_CONVERTER_PATH) + " " + args);
}

// {'model': named parameters, 'optimizer': {}, 'epoch': 399} as a torch pickle.
void write_checkpoint(const training::TorchMae& m, const std::string& path,
                      const std::string& extra_key = "") {
  c10::Dict<std::string, at::Tensor> sd;
  for (const auto& p : m.named_parameters()) sd.insert(p.key(), p.value().detach().clone());
  if (!extra_key.empty()) sd.insert(extra_key, torch::zeros({2}));
  c10::impl::GenericDict ckpt(c10::StringType::get(), c10::AnyType::get());
  ckpt.insert("model", c10::IValue(sd));
  ckpt.insert("optimizer", c10::IValue(c10::Dict<std::string, at::Tensor>()));
  ckpt.insert("epoch", c10::IValue(static_cast<std::int64_t>(399)));
  const std::vector<char> bytes = torch::pickle_save(c10::IValue(ckpt));
  std::ofstream f(path, std::ios::binary);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(f.good());
}

class MaeConvertTest : public ::testing::Test {
 protected:
  void SetUp() override {
    if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0) {
      GTEST_SKIP() << "no python3 with torch found at configure time (apt-get install "
                      "python3-torch, then re-run cmake)";
    }
    dir_ = (fs::temp_directory_path() / ("anomnovic_convert_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    if (!dir_.empty()) fs::remove_all(dir_);
  }
  std::string dir_;
};

TEST_F(MaeConvertTest, PaperSizeCheckpointConvertsToTheSameModel) {
  torch::set_num_threads(1);
  torch::NoGradGuard no_grad;
  training::MaeConfig tc;  // paper configuration: heads 12 / 16 = the converter's defaults
  auto ref = std::make_shared<training::TorchMae>(tc, /*seed=*/4242);
  ref->eval();
  write_checkpoint(*ref, dir_ + "/checkpoint-399.pth");
  const RunResult r = run_converter(dir_ + "/checkpoint-399.pth --out " + dir_ + "/model");
  ASSERT_EQ(r.exit_code, 0) << r.output;

  auto cfg = runtime::parse_mae_config(dir_ + "/model/config.json");
  ASSERT_TRUE(cfg) << cfg.error().message;
  EXPECT_EQ(cfg->image_size, 224);
  EXPECT_EQ(cfg->patch_size, 16);
  EXPECT_EQ(cfg->out_channels, 5);
  EXPECT_EQ(cfg->enc_width, 768);
  EXPECT_EQ(cfg->enc_depth, 6);
  EXPECT_EQ(cfg->enc_heads, 12);
  EXPECT_EQ(cfg->dec_width, 512);
  EXPECT_EQ(cfg->dec_depth, 8);
  EXPECT_EQ(cfg->dec_heads, 16);
  EXPECT_DOUBLE_EQ(cfg->mlp_ratio, 4.0);

  torch::manual_seed(5);
  const torch::Tensor x = torch::randn({1, 3, 224, 224});
  const torch::Tensor want = ref->forward(x).contiguous();

  runtime::WorkerPoolConfig pc;
  pc.threads = 2;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  runtime::MaeOptions o;
  o.isa = kernels::best_isa();
  auto model = runtime::MaeModel::load(dir_ + "/model", **pool, o);
  ASSERT_TRUE(model) << model.error().message;
  std::memcpy((*model)->input(), x.data_ptr<float>(), x.numel() * sizeof(float));
  (*model)->run(1);
  const float* got = (*model)->output();
  const float* w = want.data_ptr<float>();
  double err = 0, norm = 0;
  for (std::int64_t i = 0; i < want.numel(); ++i) {
    const double d = static_cast<double>(got[i]) - w[i];
    err += d * d;
    norm += static_cast<double>(w[i]) * w[i];
  }
  const double rel = std::sqrt(err / norm);
  std::printf("converted model vs libtorch: relative L2 error %.3g\n", rel);
  // Same bound and reason as test_mae_golden (fp32, different summation orders, measured
  // ~1e-6): the conversion itself is bit-exact (f32 -> f32), so any wrong tensor, transposition
  // or config field would give errors of 1e-2 or more.
  EXPECT_LT(rel, 2e-5);
}

TEST_F(MaeConvertTest, RefusesAnUnrecognisedKeyAndWritesNothing) {
  training::MaeConfig tc;
  tc.image_size = 32;
  tc.patch_size = 8;
  tc.enc_width = 64;
  tc.enc_depth = 1;
  tc.enc_heads = 1;
  tc.dec_width = 32;
  tc.dec_depth = 1;
  tc.dec_heads = 1;
  auto ref = std::make_shared<training::TorchMae>(tc, /*seed=*/1);
  write_checkpoint(*ref, dir_ + "/ckpt.pth", "head.weight");
  const RunResult r = run_converter(dir_ + "/ckpt.pth --out " + dir_ + "/model");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("head.weight"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(dir_ + "/model"));

  // The same checkpoint without the extra key, re-saved by Python's torch.save with an
  // argparse.Namespace 'args' and a 'scaler' as main_pretrain.py writes them, converts; heads
  // from the flags.
  write_checkpoint(*ref, dir_ + "/ok.pth");
  const RunResult resave = run_python(
      "-c \"import argparse, sys, torch; c = torch.load(sys.argv[1]); "
      "c['args'] = argparse.Namespace(model='mae_vit_base_patch16', mask_ratio=0.75); "
      "c['scaler'] = {'scale': 65536.0}; torch.save(c, sys.argv[1])\" " +
      dir_ + "/ok.pth");
  ASSERT_EQ(resave.exit_code, 0) << resave.output;
  const RunResult ok = run_converter(dir_ + "/ok.pth --out " + dir_ +
                                     "/model --enc-heads 1 "
                                     "--dec-heads 1");
  ASSERT_EQ(ok.exit_code, 0) << ok.output;
  auto cfg = runtime::parse_mae_config(dir_ + "/model/config.json");
  ASSERT_TRUE(cfg) << cfg.error().message;
  EXPECT_EQ(cfg->image_size, 32);
  EXPECT_EQ(cfg->enc_heads, 1);
  EXPECT_TRUE(fs::exists(dir_ + "/model/model.safetensors"));
}

}  // namespace
}  // namespace anomnovic
