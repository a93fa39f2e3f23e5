// ONNX Runtime bench baseline (bench/ort_baseline.hpp, tools/export_mae_onnx.py): a random
// small MAE exported to ONNX and run by ONNX Runtime must give our runtime's output; shape
// and library errors name what they are about. Skips unless tools/fetch-onnxruntime.sh has
// fetched the library and Debian's python3-onnx is installed (docs/onnxruntime.md).
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/runtime/mae.hpp"
#include "ort_baseline.hpp"
#include "random_mae.hpp"

namespace anomnovic::bench {
namespace {

using runtime::MaeConfig;
using runtime::MaeModel;

constexpr const char* kPython = "/usr/bin/python3";  // Debian's, with python3-onnx

std::string temp_dir(const std::string& name) {
  const auto dir = std::filesystem::temp_directory_path() /
                   ("anomnovic_test_ort_" + name + "_" + std::to_string(getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir.string();
}

MaeConfig small_config() {
  MaeConfig c;
  c.image_size = 32;
  c.patch_size = 8;  // 16 patches + CLS = 17 tokens
  c.enc_width = 64;
  c.enc_depth = 2;
  c.enc_heads = 2;  // head_dim 32
  c.dec_width = 48;
  c.dec_depth = 2;
  c.dec_heads = 3;  // head_dim 16
  return c;
}

class OrtBaselineTest : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!std::filesystem::exists(ANOMNOVIC_ORT_LIBRARY)) {
      GTEST_SKIP() << ANOMNOVIC_ORT_LIBRARY << " missing: run tools/fetch-onnxruntime.sh";
    }
    const std::string probe = std::string(kPython) + " -c 'import numpy, onnx' 2>/dev/null";
    if (std::system(probe.c_str()) != 0) {
      GTEST_SKIP() << kPython << " cannot import numpy and onnx: apt-get install python3-onnx";
    }
    dir_ = temp_dir(::testing::UnitTest::GetInstance()->current_test_info()->name());
  }
  void TearDown() override {
    if (!dir_.empty()) std::filesystem::remove_all(dir_);
  }

  // Writes a random small MAE and its ONNX export with a fixed batch; returns the .onnx path.
  std::string export_model(int batch, unsigned seed) {
    EXPECT_TRUE(testing::write_random_mae(small_config(), dir_, seed));
    const std::string onnx = dir_ + "/mae_b" + std::to_string(batch) + ".onnx";
    const std::string cmd = std::string(kPython) + " " + ANOMNOVIC_SOURCE_DIR +
                            "/tools/export_mae_onnx.py " + dir_ + " " + onnx + " --batch " +
                            std::to_string(batch) + " >/dev/null";
    EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
    return onnx;
  }

  OrtBaseline::Options options(const std::string& onnx, int batch, const float* in, float* out) {
    const MaeConfig c = small_config();
    OrtBaseline::Options o;
    o.library = ANOMNOVIC_ORT_LIBRARY;
    o.model = onnx;
    o.threads = 2;
    o.input_shape = {batch, c.in_channels, c.image_size, c.image_size};
    o.output_shape = {batch, c.out_channels, c.image_size, c.image_size};
    o.input = in;
    o.output = out;
    return o;
  }

  std::string dir_;
};

TEST_F(OrtBaselineTest, ExportRunByOnnxRuntimeMatchesOurRuntime) {
  ASSERT_TRUE(OrtBaseline::built());
  constexpr int kBatch = 2;  // two different images: catches batch/row mix-ups in the export
  const std::string onnx = export_model(kBatch, 11);
  ASSERT_FALSE(HasFailure());

  runtime::WorkerPoolConfig pc;
  pc.threads = 2;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  runtime::MaeOptions mo;
  mo.max_batch = kBatch;
  auto model = MaeModel::load(dir_, **pool, mo);
  ASSERT_TRUE(model) << model.error().message;
  const std::size_t in_n = (*model)->input_floats_per_item() * kBatch;
  const std::size_t out_n = (*model)->output_floats_per_item() * kBatch;
  std::vector<float> input(in_n);
  std::mt19937 rng(3);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  for (float& v : input) v = normal(rng);
  std::copy(input.begin(), input.end(), (*model)->input());
  (*model)->run(kBatch);

  std::vector<float> got(out_n, std::nanf(""));
  auto ort = OrtBaseline::create(options(onnx, kBatch, input.data(), got.data()));
  ASSERT_TRUE(ort) << ort.error().message;
  auto r = (*ort)->run();
  ASSERT_TRUE(r) << r.error().message;

  const float* want = (*model)->output();
  double err = 0, norm = 0;
  for (std::size_t i = 0; i < out_n; ++i) {
    ASSERT_TRUE(std::isfinite(got[i])) << "element " << i;
    err += (double(got[i]) - want[i]) * (double(got[i]) - want[i]);
    norm += double(want[i]) * want[i];
  }
  ASSERT_GT(norm, 0.0);
  // Same float32 function, different summation orders and exp/erf approximations: the bench
  // sees ~1.4e-6 at paper size. 1e-5 leaves room for that; any wrong layout, transpose,
  // missing bias or swapped weight gives O(1).
  EXPECT_LT(std::sqrt(err / norm), 1e-5);
}

TEST_F(OrtBaselineTest, BatchMismatchNamesModelAndShapes) {
  const std::string onnx = export_model(2, 12);
  ASSERT_FALSE(HasFailure());
  std::vector<float> in(3 * 32 * 32), out(5 * 32 * 32);
  auto ort = OrtBaseline::create(options(onnx, 1, in.data(), out.data()));
  ASSERT_FALSE(ort);
  EXPECT_EQ(ort.error().code, runtime::Status::kShapeMismatch);
  EXPECT_NE(ort.error().message.find(onnx), std::string::npos) << ort.error().message;
  EXPECT_NE(ort.error().message.find("[2,3,32,32]"), std::string::npos) << ort.error().message;
  EXPECT_NE(ort.error().message.find("expected [1,3,32,32]"), std::string::npos)
      << ort.error().message;
}

TEST_F(OrtBaselineTest, MissingLibraryIsNamed) {
  std::vector<float> in(3 * 32 * 32), out(5 * 32 * 32);
  OrtBaseline::Options o = options(dir_ + "/no_such.onnx", 1, in.data(), out.data());
  o.library = dir_ + "/libonnxruntime_missing.so.1";
  auto ort = OrtBaseline::create(o);
  ASSERT_FALSE(ort);
  EXPECT_EQ(ort.error().code, runtime::Status::kNotFound);
  EXPECT_NE(ort.error().message.find(o.library), std::string::npos) << ort.error().message;
}

}  // namespace
}  // namespace anomnovic::bench
