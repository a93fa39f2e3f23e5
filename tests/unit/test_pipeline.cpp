// The embeddable frame pipeline (pipeline.hpp) and its preprocessor (preprocess.hpp):
// the squash resize equals OpenCV's INTER_AREA, process() equals detect's per-image path,
// is bit-identical across runs, allocates nothing, and refuses bad frames.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <string>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "anomnovic/component/preprocess.hpp"
#include "random_mae.hpp"
#include "test_frames.hpp"

namespace {

namespace fs = std::filesystem;
using namespace anomnovic;
using component::PixelFormat;

std::vector<std::uint8_t> random_bytes(std::size_t n, unsigned seed) {
  std::mt19937 rng(seed);
  std::vector<std::uint8_t> v(n);
  for (auto& b : v) b = static_cast<std::uint8_t>(rng());
  return v;
}

// A smooth image with some structure (so area averaging sees real gradients, not only noise).
std::vector<std::uint8_t> pattern_rgb(int w, int h, unsigned seed) {
  std::vector<std::uint8_t> v = random_bytes(static_cast<std::size_t>(w) * h * 3, seed);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      std::uint8_t* p = &v[(static_cast<std::size_t>(y) * w + x) * 3];
      if ((x / 17 + y / 13) % 3 == 0) p[0] = static_cast<std::uint8_t>(x * 255 / w);
      if (x > w / 3 && x < w / 2 && y > h / 4 && y < h / 2) p[1] = 250;
    }
  }
  return v;
}

const std::array<float, 3> kMean{0.485f, 0.456f, 0.406f};
const std::array<float, 3> kStd{0.229f, 0.224f, 0.225f};

int max_abs_diff(const cv::Mat& a, const std::uint8_t* b) {
  int worst = 0;
  const std::size_t n = a.total() * a.channels();
  for (std::size_t i = 0; i < n; ++i) worst = std::max(worst, std::abs(int(a.data[i]) - int(b[i])));
  return worst;
}

struct SizeCase {
  int w, h, size;
  int cn;
};

// Non-integer ratios: the area path is OpenCV's generic INTER_AREA, bit for bit.
TEST(SquashPreprocessor, AreaShrinkEqualsOpenCvInterAreaExactly) {
  cv::setNumThreads(1);
  const SizeCase cases[] = {{640, 480, 224, 3}, {1280, 720, 224, 3}, {301, 257, 64, 3},
                            {227, 600, 224, 3}, {640, 480, 64, 1},   {1000, 999, 100, 1}};
  for (const auto& c : cases) {
    SCOPED_TRACE(std::to_string(c.w) + "x" + std::to_string(c.h) + " -> " + std::to_string(c.size) +
                 " cn " + std::to_string(c.cn));
    std::vector<std::uint8_t> px = random_bytes(static_cast<std::size_t>(c.w) * c.h * c.cn, 7);
    cv::Mat src(c.h, c.w, c.cn == 3 ? CV_8UC3 : CV_8UC1, px.data());
    cv::Mat ref;
    cv::resize(src, ref, cv::Size(c.size, c.size), 0, 0, cv::INTER_AREA);
    auto pre = component::SquashPreprocessor::configure(c.size, kMean, kStd, c.w, c.h);
    ASSERT_TRUE(pre) << pre.error().message;
    std::vector<float> out(static_cast<std::size_t>(3) * c.size * c.size);
    const component::ImageView v{c.w, c.h, c.cn == 3 ? PixelFormat::kRgb8 : PixelFormat::kMono8,
                                 static_cast<std::size_t>(c.w) * c.cn, px.data()};
    ASSERT_TRUE(pre->run(v, out.data()));
    EXPECT_EQ(std::memcmp(ref.data, pre->resized(), ref.total() * ref.channels()), 0)
        << "max |diff| " << max_abs_diff(ref, pre->resized());
  }
}

// Integer ratios (OpenCV's fast area path rounds halves up) and enlarging (OpenCV's fixed-point
// bilinear): within one 8-bit step.
TEST(SquashPreprocessor, IntegerRatioAndEnlargeWithinOneStepOfOpenCv) {
  cv::setNumThreads(1);
  const SizeCase cases[] = {
      {448, 448, 224, 3}, {128, 192, 64, 3}, {100, 80, 224, 3}, {300, 100, 224, 3}};
  for (const auto& c : cases) {
    SCOPED_TRACE(std::to_string(c.w) + "x" + std::to_string(c.h) + " -> " + std::to_string(c.size));
    std::vector<std::uint8_t> px = pattern_rgb(c.w, c.h, 3);
    cv::Mat src(c.h, c.w, CV_8UC3, px.data());
    cv::Mat ref;
    const bool shrink = c.w >= c.size && c.h >= c.size;
    cv::resize(src, ref, cv::Size(c.size, c.size), 0, 0,
               shrink ? cv::INTER_AREA : cv::INTER_LINEAR);
    auto pre = component::SquashPreprocessor::configure(c.size, kMean, kStd, c.w, c.h);
    ASSERT_TRUE(pre);
    std::vector<float> out(static_cast<std::size_t>(3) * c.size * c.size);
    ASSERT_TRUE(pre->run(
        {c.w, c.h, PixelFormat::kRgb8, static_cast<std::size_t>(c.w) * 3, px.data()}, out.data()));
    EXPECT_LE(max_abs_diff(ref, pre->resized()), 1);
  }
}

// bgr8, mono8 and a padded step give exactly the rgb8 result of the same pixels.
TEST(SquashPreprocessor, BgrMonoAndPaddedStepMatchRgb) {
  const int w = 333, h = 250, s = 64;
  std::vector<std::uint8_t> rgb = pattern_rgb(w, h, 11);
  auto pre = component::SquashPreprocessor::configure(s, kMean, kStd, 640, 480);
  ASSERT_TRUE(pre);
  const std::size_t n = static_cast<std::size_t>(3) * s * s;
  std::vector<float> ref(n), got(n);
  ASSERT_TRUE(pre->run({w, h, PixelFormat::kRgb8, static_cast<std::size_t>(w) * 3, rgb.data()},
                       ref.data()));
  // BGR with 7 bytes of row padding.
  const std::size_t step = static_cast<std::size_t>(w) * 3 + 7;
  std::vector<std::uint8_t> bgr(step * h, 0xAB);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      for (int c = 0; c < 3; ++c) {
        bgr[y * step + x * 3 + c] = rgb[(static_cast<std::size_t>(y) * w + x) * 3 + (2 - c)];
      }
    }
  }
  ASSERT_TRUE(pre->run({w, h, PixelFormat::kBgr8, step, bgr.data()}, got.data()));
  EXPECT_EQ(std::memcmp(ref.data(), got.data(), n * sizeof(float)), 0);

  // mono8 == rgb8 with R = G = B.
  std::vector<std::uint8_t> mono(static_cast<std::size_t>(w) * h), grey3(mono.size() * 3);
  for (std::size_t i = 0; i < mono.size(); ++i) {
    mono[i] = rgb[i * 3 + 1];
    grey3[i * 3] = grey3[i * 3 + 1] = grey3[i * 3 + 2] = mono[i];
  }
  ASSERT_TRUE(pre->run({w, h, PixelFormat::kRgb8, static_cast<std::size_t>(w) * 3, grey3.data()},
                       ref.data()));
  ASSERT_TRUE(
      pre->run({w, h, PixelFormat::kMono8, static_cast<std::size_t>(w), mono.data()}, got.data()));
  EXPECT_EQ(std::memcmp(ref.data(), got.data(), n * sizeof(float)), 0);

  // Normalisation: one value checked by hand.
  EXPECT_FLOAT_EQ(got[0], (pre->resized()[0] / 255.0f - kMean[0]) / kStd[0]);
}

TEST(SquashPreprocessor, RefusesBadViewsAndConfig) {
  auto pre = component::SquashPreprocessor::configure(32, kMean, kStd, 100, 50);
  ASSERT_TRUE(pre);
  std::vector<std::uint8_t> px(200 * 60 * 3, 1);
  std::vector<float> out(3 * 32 * 32);
  EXPECT_FALSE(pre->run({101, 50, PixelFormat::kRgb8, 303, px.data()}, out.data()));  // too wide
  EXPECT_FALSE(pre->run({100, 51, PixelFormat::kRgb8, 300, px.data()}, out.data()));  // too tall
  EXPECT_FALSE(pre->run({100, 50, PixelFormat::kRgb8, 299, px.data()}, out.data()));  // step
  EXPECT_FALSE(pre->run({0, 50, PixelFormat::kRgb8, 300, px.data()}, out.data()));
  EXPECT_FALSE(pre->run({100, 50, PixelFormat::kRgb8, 300, nullptr}, out.data()));
  EXPECT_TRUE(pre->run({100, 50, PixelFormat::kRgb8, 300, px.data()}, out.data()));
  auto bad = component::SquashPreprocessor::configure(0, kMean, kStd, 100, 50);
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("size"), std::string::npos);
}

TEST(FrameCheck, EachReason) {
  using component::check_frame;
  using component::FrameReject;
  PixelFormat f{};
  EXPECT_EQ(check_frame(4, 2, "rgb8", 12, 24, 100, 100, &f), FrameReject::kNone);
  EXPECT_EQ(f, PixelFormat::kRgb8);
  EXPECT_EQ(check_frame(4, 2, "mono8", 4, 8, 100, 100, &f), FrameReject::kNone);
  EXPECT_EQ(f, PixelFormat::kMono8);
  EXPECT_EQ(check_frame(4, 2, "rgba8", 16, 32, 100, 100, &f), FrameReject::kEncoding);
  EXPECT_EQ(check_frame(4, 2, "", 12, 24, 100, 100, &f), FrameReject::kEncoding);
  EXPECT_EQ(check_frame(0, 2, "rgb8", 0, 0, 100, 100, &f), FrameReject::kZeroSize);
  EXPECT_EQ(check_frame(4, 0, "rgb8", 12, 0, 100, 100, &f), FrameReject::kZeroSize);
  EXPECT_EQ(check_frame(101, 2, "rgb8", 303, 606, 100, 100, &f), FrameReject::kTooLarge);
  EXPECT_EQ(check_frame(4, 2, "bgr8", 12, 0, 100, 100, &f), FrameReject::kEmptyData);
  EXPECT_EQ(check_frame(4, 2, "rgb8", 11, 22, 100, 100, &f), FrameReject::kStepTooSmall);
  EXPECT_EQ(check_frame(4, 2, "rgb8", 12, 23, 100, 100, &f), FrameReject::kSizeMismatch);
  // step * height = 4194305 * 1024 = 2^32 + 1024: a 32-bit product wraps to 1024 bytes.
  const std::uint32_t step = 4194305u, height = 1024u;
  EXPECT_EQ(static_cast<std::uint32_t>(step * height), 1024u);
  EXPECT_EQ(check_frame(16, height, "rgb8", step, 1024, 100000, 100000, &f),
            FrameReject::kSizeMismatch);
  EXPECT_STREQ(component::to_string(FrameReject::kSizeMismatch), "size_mismatch");
}

class PipelineTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = (fs::temp_directory_path() /
            ("anomnovic_pipeline_" + std::to_string(getpid()) + "_" +
             ::testing::UnitTest::GetInstance()->current_test_info()->name()))
               .string();
    runtime::MaeConfig c = anomnovic::testing::tiny_mae_config();
    ASSERT_TRUE(anomnovic::testing::write_random_mae(c, dir_ + "/model", 5));
    cfg_.model_dir = dir_ + "/model";
    cfg_.max_detections = 8;
    cfg_.max_frame_width = 640;
    cfg_.max_frame_height = 480;
    cfg_.threads = 2;
    // Loose thresholds so a random MAE yields boxes.
    anomnovic::testing::loose_localize(cfg_.localize);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string dir_;
  component::PipelineConfig cfg_;
};

TEST_F(PipelineTest, EqualsDetectPathAndIsBitIdenticalAcrossRuns) {
  auto p = component::Pipeline::configure(cfg_);
  ASSERT_TRUE(p) << p.error().message;
  component::Detections d1 = p->make_detections(), d2 = p->make_detections();
  const int w = 320, h = 240;
  std::vector<std::uint8_t> px = pattern_rgb(w, h, 21);
  const component::FrameView f{w, h, PixelFormat::kRgb8, static_cast<std::size_t>(w) * 3,
                               px.data()};
  ASSERT_EQ(p->process(f, d1), component::ProcessStatus::kOk);
  std::vector<float> out1(p->model().output(),
                          p->model().output() + p->model().output_floats_per_item());
  // Another frame in between, then the first again: same bits.
  std::vector<std::uint8_t> other = pattern_rgb(w, h, 99);
  ASSERT_EQ(
      p->process({w, h, PixelFormat::kRgb8, static_cast<std::size_t>(w) * 3, other.data()}, d2),
      component::ProcessStatus::kOk);
  ASSERT_EQ(p->process(f, d2), component::ProcessStatus::kOk);
  EXPECT_EQ(std::memcmp(out1.data(), p->model().output(), out1.size() * sizeof(float)), 0);
  ASSERT_EQ(d1.count, d2.count);
  EXPECT_GT(d1.count, 0) << "thresholds give no boxes on the random model: the comparison is void";
  for (int i = 0; i < d1.count; ++i) {
    EXPECT_EQ(std::memcmp(&d1.boxes[i], &d2.boxes[i], sizeof(component::Box)), 0) << i;
  }
  EXPECT_EQ(d1.frame_width, w);
  EXPECT_GT(d1.times.mae_ms, 0.0f);
  EXPECT_GE(d1.times.total_ms, d1.times.mae_ms);

  // detect's per-image path: to_normalized_chw -> MaeModel -> Localizer, separately built.
  auto pool = runtime::WorkerPool::create({});
  ASSERT_TRUE(pool);
  runtime::MaeOptions mo;
  mo.isa = p->isa();
  auto model = runtime::MaeModel::load(cfg_.model_dir, **pool, mo);
  ASSERT_TRUE(model);
  component::RgbImage img;
  img.width = w;
  img.height = h;
  img.pixels = px;
  const auto& mc = (*model)->config();
  component::to_normalized_chw(img, mc.image_size, mc.input_mean, mc.input_std, (*model)->input());
  (*model)->run(1);
  auto loc = component::Localizer::configure(cfg_.localize, mc.image_size, cfg_.max_detections);
  ASSERT_TRUE(loc);
  std::vector<component::Box> boxes(8);
  const int n = loc->run((*model)->output(), (*model)->input(), w, h, boxes.data());
  ASSERT_EQ(n, d1.count);
  for (int i = 0; i < n; ++i) {
    EXPECT_EQ(boxes[i].x, d1.boxes[i].x);
    EXPECT_EQ(boxes[i].y, d1.boxes[i].y);
    EXPECT_EQ(boxes[i].w, d1.boxes[i].w);
    EXPECT_EQ(boxes[i].h, d1.boxes[i].h);
    EXPECT_EQ(boxes[i].score, d1.boxes[i].score);
  }
}

TEST_F(PipelineTest, ProcessAllocatesNothing) {
  auto p = component::Pipeline::configure(cfg_);
  ASSERT_TRUE(p) << p.error().message;
  component::Detections d = p->make_detections();
  std::vector<std::uint8_t> a = pattern_rgb(640, 480, 1), b = random_bytes(300 * 200, 2);
  ASSERT_EQ(p->process({640, 480, PixelFormat::kRgb8, 640 * 3, a.data()}, d),
            component::ProcessStatus::kOk);  // warm-up
  anomnovic::testing::AllocCounter counter;
  for (int i = 0; i < 20; ++i) {
    // Alternate sizes and formats: the preprocessor rebuilds its tables in place.
    ASSERT_EQ(p->process({640, 480, PixelFormat::kRgb8, 640 * 3, a.data()}, d),
              component::ProcessStatus::kOk);
    ASSERT_EQ(p->process({300, 200, PixelFormat::kMono8, 300, b.data()}, d),
              component::ProcessStatus::kOk);
  }
  EXPECT_EQ(counter.allocations(), 0u);
}

// The shift ensemble (mae_shifts.hpp) inside the pipeline: k^2 MAE copies per frame, still no
// allocation, same bits for the same frame, and boxes from the averaged maps (not the plain
// MAE's, checked on the maps themselves).
TEST_F(PipelineTest, ShiftEnsembleAllocatesNothingAndIsDeterministic) {
  cfg_.localize.mae_shifts = 2;
  auto p = component::Pipeline::configure(cfg_);
  ASSERT_TRUE(p) << p.error().message;
  component::Detections d1 = p->make_detections(), d2 = p->make_detections();
  std::vector<std::uint8_t> a = pattern_rgb(640, 480, 1), b = random_bytes(300 * 200, 2);
  const component::FrameView fa{640, 480, PixelFormat::kRgb8, 640 * 3, a.data()};
  ASSERT_EQ(p->process(fa, d1), component::ProcessStatus::kOk);
  EXPECT_GT(d1.count, 0) << "thresholds give no boxes on the random model: the test is void";
  {
    anomnovic::testing::AllocCounter counter;
    for (int i = 0; i < 20; ++i) {
      ASSERT_EQ(p->process(fa, d2), component::ProcessStatus::kOk);
      ASSERT_EQ(p->process({300, 200, PixelFormat::kMono8, 300, b.data()}, d2),
                component::ProcessStatus::kOk);
    }
    EXPECT_EQ(counter.allocations(), 0u);
  }
  ASSERT_EQ(p->process(fa, d2), component::ProcessStatus::kOk);
  ASSERT_EQ(d1.count, d2.count);
  for (int i = 0; i < d1.count; ++i) {
    // Field by field: the struct's padding bytes are not part of the result.
    const component::Box &x = d1.boxes[i], &y = d2.boxes[i];
    EXPECT_TRUE(x.x == y.x && x.y == y.y && x.w == y.w && x.h == y.h && x.score == y.score &&
                x.source == y.source)
        << i;
  }
  // The localizer saw the ensemble's maps: its anomaly probability differs from the plain
  // MAE's (batch item 0 of the model's output) somewhere on the table.
  const std::size_t plane =
      static_cast<std::size_t>(p->mae_config().image_size) * p->mae_config().image_size;
  const float* plain_logit = p->model().output() + 4 * plane;
  const auto pa = p->localizer().anomaly_prob();
  const auto table = p->localizer().table_mask();
  int differ = 0;
  for (std::size_t i = 0; i < plane; ++i) {
    if (!table[i]) continue;
    const float plain = 1.0f / (1.0f + std::exp(-plain_logit[i]));
    differ += std::fabs(plain - pa[i]) > 1e-4f;
  }
  EXPECT_GT(differ, 0);

  // Zoomed map (64 -> 96 px, 2 x 2 windows of 64, each with the 2 x 2 shifts): the Localizer
  // runs on the 96 x 96 map, still without allocating.
  {
    auto cz = cfg_;
    cz.localize.mae_zoom = 1.5f;
    auto pz = component::Pipeline::configure(cz);
    ASSERT_TRUE(pz) << pz.error().message;
    EXPECT_EQ(pz->localizer().map_size(), 96);
    component::Detections dz = pz->make_detections();
    ASSERT_EQ(pz->process(fa, dz), component::ProcessStatus::kOk);
    const int first = dz.count;
    const component::Box first_box = dz.boxes[0];
    anomnovic::testing::AllocCounter counter;
    for (int i = 0; i < 10; ++i) {
      ASSERT_EQ(pz->process({300, 200, PixelFormat::kMono8, 300, b.data()}, dz),
                component::ProcessStatus::kOk);
      ASSERT_EQ(pz->process(fa, dz), component::ProcessStatus::kOk);
    }
    EXPECT_EQ(counter.allocations(), 0u);
    ASSERT_EQ(dz.count, first);
    ASSERT_GT(first, 0);
    EXPECT_TRUE(dz.boxes[0].x == first_box.x && dz.boxes[0].w == first_box.w &&
                dz.boxes[0].score == first_box.score);
  }

  auto c = cfg_;
  c.localize.mae_zoom = 5.0f;
  auto ez = component::Pipeline::configure(c);
  ASSERT_FALSE(ez);
  EXPECT_NE(ez.error().message.find("mae_zoom"), std::string::npos) << ez.error().message;
  c = cfg_;
  c.localize.mae_shifts = 3;  // does not divide the patch size 16
  auto e = component::Pipeline::configure(c);
  ASSERT_FALSE(e);
  EXPECT_NE(e.error().message.find("mae_shifts: expected a divisor of the patch size 16"),
            std::string::npos)
      << e.error().message;
  c.localize.mae_shifts = 0;
  e = component::Pipeline::configure(c);
  ASSERT_FALSE(e);
  EXPECT_NE(e.error().message.find("mae_shifts"), std::string::npos) << e.error().message;
}

TEST_F(PipelineTest, BadFramesAndConfigErrors) {
  auto p = component::Pipeline::configure(cfg_);
  ASSERT_TRUE(p);
  component::Detections d = p->make_detections();
  std::vector<std::uint8_t> px(700 * 500 * 3);
  EXPECT_EQ(p->process({700, 480, PixelFormat::kRgb8, 2100, px.data()}, d),
            component::ProcessStatus::kBadFrame);
  EXPECT_EQ(p->process({64, 64, PixelFormat::kRgb8, 100, px.data()}, d),
            component::ProcessStatus::kBadFrame);
  component::Detections small;
  EXPECT_EQ(p->process({64, 64, PixelFormat::kRgb8, 192, px.data()}, small),
            component::ProcessStatus::kSmallOutput);

  auto c = cfg_;
  c.model_dir = dir_ + "/nope";
  auto e1 = component::Pipeline::configure(c);
  ASSERT_FALSE(e1);
  EXPECT_NE(e1.error().message.find(dir_ + "/nope"), std::string::npos) << e1.error().message;
  c = cfg_;
  c.max_detections = 0;
  auto e2 = component::Pipeline::configure(c);
  ASSERT_FALSE(e2);
  EXPECT_NE(e2.error().message.find("max_detections"), std::string::npos);
  c = cfg_;
  c.localize.connectivity = 5;
  auto e3 = component::Pipeline::configure(c);
  ASSERT_FALSE(e3);
  EXPECT_NE(e3.error().message.find("connectivity"), std::string::npos) << e3.error().message;
}

}  // namespace
