// The tower's preprocessing and CLI path: open_clip's squash eval transform (PIL bicubic, as
// replicated by the Cropper on a whole-frame crop) against the fixtures' preprocess/ squash
// cases, and `anomnovic infer tower` on the fixture PNGs against pooled_normalized.npy.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/component/crops.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/runtime/npy.hpp"

namespace {

namespace fs = std::filesystem;
namespace rt = anomnovic::runtime;
using namespace anomnovic::component;

const std::string kDir = ANOMNOVIC_CLIP_VIT_FIXTURE_DIR;

#define SKIP_IF_NO_FIXTURES()                                                         \
  if (!fs::is_directory(kDir)) {                                                      \
    GTEST_SKIP() << "fixture directory missing: " << kDir                             \
                 << " (expected ../shared/fixtures/clip-vit next to the repository)"; \
  }

// Squash (Resize((S,S), bicubic)) is replicated exactly, so the only difference allowed is the
// float op order of (v/255 - mean)/std: 1e-6 (README advice for inputs.npy).
TEST(ClipTowerPreprocess, SquashMatchesOpenClipTransform) {
  SKIP_IF_NO_FIXTURES();
  std::ifstream in(kDir + "/preprocess/cases.json");
  ASSERT_TRUE(in);
  const nlohmann::json cases = nlohmann::json::parse(in);
  int checked = 0;
  for (const auto& c : cases.at("cases")) {
    if (c.at("resize_mode") != "squash") continue;  // shortest + center crop: not implemented
    const std::string png = kDir + "/preprocess/" + c.at("png").get<std::string>();
    SCOPED_TRACE(png);
    auto image = read_rgb(png);
    ASSERT_TRUE(image) << image.error().message;
    const int size = c.at("image_size").get<int>();
    CropConfig cc;  // defaults: OpenAI mean / std
    cc.dilation = 1.0f;
    cc.square = false;
    cc.border = CropBorder::kClip;
    cc.max_frame_width = image->width;
    cc.max_frame_height = image->height;
    auto cropper = Cropper::configure(cc, 1, size);
    ASSERT_TRUE(cropper) << cropper.error().message;
    std::vector<float> got(3 * static_cast<std::size_t>(size) * size);
    Box whole;
    whole.w = static_cast<float>(image->width);
    whole.h = static_cast<float>(image->height);
    ASSERT_EQ(
        cropper->run(image->pixels.data(), image->width, image->height, &whole, 1, got.data()), 1);
    auto want = rt::read_npy_f32(kDir + "/preprocess/" + c.at("output").get<std::string>());
    ASSERT_TRUE(want) << want.error().message;
    ASSERT_EQ(want->data.size(), got.size());
    double max_abs = 0;
    for (std::size_t i = 0; i < got.size(); ++i) {
      max_abs = std::max(max_abs, std::fabs(static_cast<double>(got[i]) - want->data[i]));
    }
    EXPECT_LE(max_abs, 1e-6);
    ++checked;
  }
  EXPECT_GT(checked, 0);
}

// The CLI end to end on the fixture PNGs (already image_size, so the resize is the identity):
// the written [N, F] equals pooled_normalized within the golden tolerance (atol 1e-4).
TEST(ClipTowerCli, InferTowerMatchesFixture) {
  SKIP_IF_NO_FIXTURES();
  const std::string dir = kDir + "/quickgelu";
  const fs::path out = fs::temp_directory_path() / "anomnovic_test_clip_tower_cli.npy";
  std::string cmd = std::string("\"") + ANOMNOVIC_CLI_PATH + "\" infer tower --model \"" + dir +
                    "\" --out \"" + out.string() + "\" --threads 2";
  for (int i = 0; i < 4; ++i)
    cmd += " --image \"" + dir + "/images/img" + std::to_string(i) + ".png\"";
  cmd += " > /dev/null 2>&1";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  auto got = rt::read_npy_f32(out.string());
  ASSERT_TRUE(got) << got.error().message;
  auto want = rt::read_npy_f32(dir + "/pooled_normalized.npy");
  ASSERT_TRUE(want) << want.error().message;
  EXPECT_EQ(got->shape, want->shape);
  ASSERT_EQ(got->data.size(), want->data.size());
  for (std::size_t i = 0; i < got->data.size(); ++i) {
    EXPECT_NEAR(got->data[i], want->data[i], 1e-4) << i;
  }
  fs::remove(out);
  // A bad model directory fails with a message and a non-zero status.
  const std::string bad = std::string("\"") + ANOMNOVIC_CLI_PATH +
                          "\" infer tower --model /nonexistent --image \"" + dir +
                          "/images/img0.png\" --out \"" + out.string() + "\" > /dev/null 2>&1";
  EXPECT_NE(std::system(bad.c_str()), 0);
}

}  // namespace
