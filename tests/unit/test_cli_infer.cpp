// `anomnovic infer mae` end to end: the executable on a PNG gives exactly what the graph gives,
// and bad input exits non-zero with a message naming the file, writing nothing.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <string>

#include "anomnovic/component/image_io.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/npy.hpp"
#include "random_mae.hpp"
#include "run_command.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

using testing::RunResult;

RunResult run_cli(const std::string& args) {
  return testing::run_command(std::string(ANOMNOVIC_CLI_PATH) + " " + args);
}

class CliInferTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = (fs::temp_directory_path() / ("anomnovic_cli_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    config_.image_size = 32;
    config_.patch_size = 8;
    config_.enc_width = 64;
    config_.enc_depth = 1;
    config_.enc_heads = 2;
    config_.dec_width = 32;
    config_.dec_depth = 1;
    config_.dec_heads = 2;
    ASSERT_TRUE(testing::write_random_mae(config_, dir_ + "/model", 3));
    cv::Mat img(48, 64, CV_8UC3);  // non-square, larger than the model input
    for (int y = 0; y < img.rows; ++y) {
      for (int x = 0; x < img.cols; ++x) {
        img.at<cv::Vec3b>(y, x) = cv::Vec3b(static_cast<uchar>(x * 4), static_cast<uchar>(y * 5),
                                            static_cast<uchar>((x + y) * 2));
      }
    }
    ASSERT_TRUE(cv::imwrite(dir_ + "/frame.png", img));
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string dir_;
  runtime::MaeConfig config_;
};

TEST_F(CliInferTest, WritesTheGraphOutputAsNpy) {
  const RunResult r = run_cli("infer mae --model " + dir_ + "/model --image " + dir_ +
                              "/frame.png --out " + dir_ + "/out.npy --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  auto got = runtime::read_npy_f32(dir_ + "/out.npy");
  ASSERT_TRUE(got) << got.error().message;
  EXPECT_EQ(got->shape, (std::vector<std::int64_t>{5, 32, 32}));

  runtime::WorkerPoolConfig pc;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  runtime::MaeOptions o;
  o.isa = kernels::best_isa();
  auto m = runtime::MaeModel::load(dir_ + "/model", **pool, o);
  ASSERT_TRUE(m) << m.error().message;
  auto image = component::read_rgb(dir_ + "/frame.png");
  ASSERT_TRUE(image);
  component::to_normalized_chw(*image, 32, config_.input_mean, config_.input_std, (*m)->input());
  (*m)->run(1);
  ASSERT_EQ(got->data.size(), (*m)->output_floats_per_item());
  EXPECT_EQ(std::memcmp(got->data.data(), (*m)->output(), got->data.size() * sizeof(float)), 0);
}

TEST_F(CliInferTest, UnreadableImageExitsNonZeroNamingTheFileAndWritesNothing) {
  std::ofstream(dir_ + "/broken.png") << "not a png";
  const RunResult r = run_cli("infer mae --model " + dir_ + "/model --image " + dir_ +
                              "/broken.png --out " + dir_ + "/out.npy");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find(dir_ + "/broken.png"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(dir_ + "/out.npy"));
}

TEST_F(CliInferTest, TruncatedWeightsExitNonZeroNamingTheFile) {
  // Truncate the weights file: the header no longer fits.
  fs::resize_file(dir_ + "/model/model.safetensors", 100);
  const RunResult r = run_cli("infer mae --model " + dir_ + "/model --image " + dir_ +
                              "/frame.png --out " + dir_ + "/out.npy");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find("model.safetensors"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(dir_ + "/out.npy"));
}

TEST_F(CliInferTest, UnknownIsaIsRefused) {
  const RunResult r = run_cli("infer mae --isa sse9 --model " + dir_ + "/model --image " + dir_ +
                              "/frame.png --out " + dir_ + "/out.npy");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find("unknown ISA"), std::string::npos) << r.output;
}

}  // namespace
}  // namespace anomnovic
