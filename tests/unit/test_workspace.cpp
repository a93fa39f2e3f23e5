// test_workspace.cpp: the synthetic workspace renderer (training/workspace.hpp, camera.hpp) and
// `anomnovic-train workspace`. The data it renders from (textures, backgrounds, RGBA objects) is
// generated here into a temporary directory.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <set>

#include "anomnovic/training/camera.hpp"
#include "anomnovic/training/workspace.hpp"
#include "run_command.hpp"

namespace fs = std::filesystem;
using anomnovic::testing::run_command;
using namespace anomnovic::training;

namespace {

constexpr double kPi = 3.14159265358979323846;

// ---- synthetic data directory -------------------------------------------------------------

void write_index(const fs::path& file, const std::string& key, const nlohmann::json& entries) {
  std::ofstream(file) << nlohmann::json{{key, entries}}.dump(1);
}

// A solid-colour RGBA sprite: disc or square; transparent pixels carry the same colour so that
// interpolated colours stay pure.
cv::Mat sprite_bgra(cv::Scalar bgr, bool disc, int size = 96) {
  cv::Mat m(size, size, CV_8UC4, cv::Scalar(bgr[0], bgr[1], bgr[2], 0));
  std::vector<cv::Mat> ch;
  cv::split(m, ch);
  if (disc) {
    cv::circle(ch[3], {size / 2, size / 2}, size / 2 - 2, cv::Scalar(255), cv::FILLED, cv::LINE_AA);
  } else {
    ch[3](cv::Rect(2, 2, size - 4, size - 4)).setTo(255);
  }
  cv::merge(ch, m);
  return m;
}

const fs::path& data_dir() {
  static const fs::path dir = [] {
    const fs::path d =
        fs::temp_directory_path() / ("anomnovic_ws_data_" + std::to_string(getpid()));
    fs::remove_all(d);
    fs::create_directories(d / "textures");
    fs::create_directories(d / "backgrounds");
    fs::create_directories(d / "objects");
    // Textures: wood-like stripes with noise, and a uniform grey (for exact colour tests).
    cv::Mat wood(256, 256, CV_8UC3);
    std::mt19937 rng(7);
    std::uniform_int_distribution<int> n(-12, 12);
    for (int y = 0; y < wood.rows; ++y) {
      for (int x = 0; x < wood.cols; ++x) {
        const double s = 0.5 + 0.5 * std::sin(x * 0.21 + 3 * std::sin(y * 0.03));
        wood.at<cv::Vec3b>(y, x) = cv::Vec3b(cv::saturate_cast<uchar>(60 + 40 * s + n(rng)),
                                             cv::saturate_cast<uchar>(110 + 50 * s + n(rng)),
                                             cv::saturate_cast<uchar>(150 + 60 * s + n(rng)));
      }
    }
    cv::imwrite((d / "textures" / "wood.png").string(), wood);
    cv::imwrite((d / "textures" / "grey.png").string(),
                cv::Mat(64, 64, CV_8UC3, cv::Scalar(128, 128, 128)));
    write_index(
        d / "textures" / "textures.json", "textures",
        {{{"file", "wood.png"}, {"kind", "wood"}, {"source", "test"}, {"license", "CC0"}},
         {{"file", "grey.png"}, {"kind", "plain"}, {"source", "test"}, {"license", "CC0"}}});
    cv::Mat bg(200, 320, CV_8UC3);
    for (int y = 0; y < bg.rows; ++y) {
      for (int x = 0; x < bg.cols; ++x) bg.at<cv::Vec3b>(y, x) = cv::Vec3b(x * 255 / 320, 90, y);
    }
    cv::circle(bg, {100, 60}, 30, cv::Scalar(20, 200, 240), cv::FILLED);
    cv::imwrite((d / "backgrounds" / "gradient.png").string(), bg);
    cv::imwrite((d / "backgrounds" / "dark.png").string(),
                cv::Mat(64, 64, CV_8UC3, cv::Scalar(30, 30, 30)));
    write_index(d / "backgrounds" / "backgrounds.json", "backgrounds",
                {{{"file", "gradient.png"}, {"source", "test"}, {"license", "CC0"}},
                 {{"file", "dark.png"}, {"source", "test"}, {"license", "CC0"}}});
    // Objects: test split (red disc, blue square, green disc, ...), 6 distractors.
    nlohmann::json objs = nlohmann::json::array();
    auto add = [&](const std::string& id, const std::string& name, const std::string& split,
                   const cv::Mat& m) {
      cv::imwrite((d / "objects" / (id + ".png")).string(), m);
      objs.push_back({{"id", id},
                      {"name", name},
                      {"file", id + ".png"},
                      {"source", "test"},
                      {"license", "CC0"},
                      {"split", split}});
    };
    add("t0", "red disc", "test", sprite_bgra({0, 0, 255}, true));
    add("t1", "blue square", "test", sprite_bgra({255, 0, 0}, false));
    add("t2", "green disc", "test", sprite_bgra({0, 255, 0}, true));
    add("t3", "yellow square", "test", sprite_bgra({0, 230, 230}, false, 64));
    add("t4", "magenta disc", "test", sprite_bgra({230, 0, 230}, true, 48));
    for (int k = 0; k < 6; ++k) {
      add("d" + std::to_string(k), "distractor " + std::to_string(k), "distractor",
          sprite_bgra({40.0 * k, 200, 100}, k % 2 == 0, 64));
    }
    add("r0", "train thing", "train", sprite_bgra({10, 20, 30}, true, 32));
    write_index(d / "objects" / "objects.json", "objects", objs);
    return d;
  }();
  return dir;
}

// Removes the generated data directory after the last test.
class RemoveDataDir : public ::testing::Environment {
 public:
  void TearDown() override { fs::remove_all(data_dir()); }
};
[[maybe_unused]] ::testing::Environment* const kRemoveDataDir =
    ::testing::AddGlobalTestEnvironment(new RemoveDataDir);

fs::path fresh_dir(const std::string& name) {
  const fs::path p =
      fs::temp_directory_path() / ("anomnovic_ws_" + name + "_" + std::to_string(getpid()));
  fs::remove_all(p);
  return p;
}

std::string read_bytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

double iou(const cv::Mat& a, const cv::Mat& b) {
  cv::Mat i, u;
  cv::bitwise_and(a, b, i);
  cv::bitwise_or(a, b, u);
  const int nu = cv::countNonZero(u);
  return nu == 0 ? 1.0 : static_cast<double>(cv::countNonZero(i)) / nu;
}

std::string cli() { return std::string(ANOMNOVIC_TRAIN_PATH) + " workspace"; }

}  // namespace

// ---- camera --------------------------------------------------------------------------------

TEST(FisheyeCamera, ProjectionMatchesTheKannalaBrandtFormula) {
  const FisheyeCamera cam = FisheyeCamera::for_resolution(640, 480);
  const std::vector<Eigen::Vector3d> pts = {
      {0.3, -0.2, 1.0}, {-0.9, 0.4, 0.7}, {0.01, 0.02, 2.0}, {1.5, 1.1, 0.3}, {-0.2, 0.1, -0.1}};
  for (const auto& X : pts) {
    const double a = X.x() / X.z(), b = X.y() / X.z();
    const double r = std::hypot(X.x(), X.y());
    const double theta = std::atan2(r, X.z());
    const auto& k = cam.k;
    const double t2 = theta * theta;
    const double td =
        theta * (1 + k[0] * t2 + k[1] * t2 * t2 + k[2] * std::pow(t2, 3) + k[3] * std::pow(t2, 4));
    // Written with a, b for Z > 0 (as OpenCV does); the same direction for Z < 0.
    const Eigen::Vector2d dir =
        X.z() > 0 ? Eigen::Vector2d(a, b) / std::hypot(a, b) : Eigen::Vector2d(X.x(), X.y()) / r;
    const Eigen::Vector2d expect(cam.fx * td * dir.x() + cam.cx, cam.fy * td * dir.y() + cam.cy);
    EXPECT_LT((cam.project(X) - expect).norm(), 1e-9) << X.transpose();
  }
}

TEST(FisheyeCamera, ProjectionMatchesOpenCvFisheye) {
  const FisheyeCamera cam = FisheyeCamera::for_resolution(1920, 1440);
  std::vector<cv::Point3d> obj;
  for (double x = -1.2; x <= 1.2; x += 0.3) {
    for (double y = -0.9; y <= 0.9; y += 0.3) obj.push_back({x, y, 1.0});
  }
  const cv::Matx33d K(cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1);
  const cv::Vec4d D(cam.k[0], cam.k[1], cam.k[2], cam.k[3]);
  std::vector<cv::Point2d> img;
  cv::fisheye::projectPoints(obj, img, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), K, D);
  for (std::size_t i = 0; i < obj.size(); ++i) {
    const Eigen::Vector2d uv = cam.project({obj[i].x, obj[i].y, obj[i].z});
    EXPECT_NEAR(uv.x(), img[i].x, 1e-6);
    EXPECT_NEAR(uv.y(), img[i].y, 1e-6);
  }
}

TEST(FisheyeCamera, HorizontalFovAndResolutionScaling) {
  const FisheyeCamera a = FisheyeCamera::for_resolution(640, 480);
  const FisheyeCamera b = FisheyeCamera::for_resolution(1920, 1440);
  EXPECT_NEAR(b.fx, 3 * a.fx, 1e-9);
  EXPECT_DOUBLE_EQ(a.cx, 320.0);
  EXPECT_DOUBLE_EQ(a.cy, 240.0);
  const double half = 0.5 * kDefaultHfovDeg * kPi / 180.0;
  const Eigen::Vector3d edge(std::sin(half), 0, std::cos(half));
  EXPECT_NEAR(a.project(edge).x(), 640.0, 1e-9);
  EXPECT_NEAR(b.project(-edge + Eigen::Vector3d(0, 0, 2 * std::cos(half))).x(), 0.0, 1e-9);
  // The same direction lands on the same relative pixel position at both resolutions.
  const Eigen::Vector3d d(0.4, -0.3, 0.8);
  EXPECT_NEAR(b.project(d).x(), 3 * a.project(d).x(), 1e-9);
  EXPECT_NEAR(b.project(d).y(), 3 * a.project(d).y(), 1e-9);
}

TEST(FisheyeCamera, UnprojectInvertsProject) {
  const FisheyeCamera cam = FisheyeCamera::for_resolution(640, 480);
  double worst_px = 0, worst_dir = 0;
  for (int y = 0; y <= 480; y += 16) {
    for (int x = 0; x <= 640; x += 16) {
      const Eigen::Vector2d uv(x, y);
      const Eigen::Vector3d d = cam.unproject(uv);
      EXPECT_NEAR(d.norm(), 1.0, 1e-12);
      worst_px = std::max(worst_px, (cam.project(d) - uv).norm());
    }
  }
  for (double t = 0.0; t < 1.5; t += 0.05) {
    for (double p = 0; p < 2 * kPi; p += 0.4) {
      const Eigen::Vector3d d(std::sin(t) * std::cos(p), std::sin(t) * std::sin(p), std::cos(t));
      worst_dir = std::max(worst_dir, (cam.unproject(cam.project(d)) - d).norm());
    }
  }
  EXPECT_LT(worst_px, 1e-8);
  EXPECT_LT(worst_dir, 1e-10);
}

TEST(HeadRig, ExtrinsicsAreARotationAndLookDownAtTheTable) {
  const HeadRig rig;
  for (int cell = 0; cell < kGridCells; ++cell) {
    const auto e = rig.extrinsics(grid_pose(cell));
    EXPECT_LT((e.r_tc.transpose() * e.r_tc - Eigen::Matrix3d::Identity()).norm(), 1e-12);
    EXPECT_NEAR(e.r_tc.determinant(), 1.0, 1e-12);
    // The optical axis points down and hits the table plane in front of the robot.
    const Eigen::Vector3d fwd = e.r_tc.col(2);
    ASSERT_LT(fwd.z(), 0);
    const Eigen::Vector3d hit = e.centre - (e.centre.z() / fwd.z()) * fwd;
    EXPECT_GT(hit.y(), -0.05) << cell;
    // Camera y (image down) has no component along the table's x at zero roll.
    EXPECT_NEAR(e.r_tc.col(0).z(), 0.0, 1e-12);
  }
}

// ---- table mask ----------------------------------------------------------------------------

TEST(TableMask, TriangulatedMaskMatchesPerPixelRayPlaneTest) {
  const FisheyeCamera cam = FisheyeCamera::for_resolution(320, 240);
  const HeadRig rig;
  const TableGeometry table;
  for (int cell = 0; cell < kGridCells; ++cell) {
    const auto e = rig.extrinsics(grid_pose(cell));
    const cv::Mat tri = table_mask(cam, e, table);
    const cv::Mat ref = table_mask_per_pixel(cam, e, table);
    ASSERT_GT(cv::countNonZero(ref), 320 * 240 / 10) << cell;
    EXPECT_GT(iou(tri, ref), 0.99) << "cell " << cell;
  }
  // Full resolution, an off-grid pose that sees two table corners.
  const FisheyeCamera big = FisheyeCamera::for_resolution(1920, 1440);
  const auto e = rig.extrinsics({27.3, 38.8});
  EXPECT_GT(iou(table_mask(big, e, table), table_mask_per_pixel(big, e, table)), 0.995);
}

TEST(TableMask, ClipsTheTableBehindTheCamera) {
  // Looking almost straight down from close: most of the rectangle is behind the image plane.
  const FisheyeCamera cam = FisheyeCamera::for_resolution(320, 240);
  HeadRig rig;
  rig.joint = Eigen::Vector3d(0.0, 0.4, 0.3);
  const TableGeometry table;
  const auto e = rig.extrinsics({0, 10});
  const cv::Mat tri = table_mask(cam, e, table);
  const cv::Mat ref = table_mask_per_pixel(cam, e, table);
  EXPECT_GT(cv::countNonZero(ref), 1000);
  EXPECT_GT(iou(tri, ref), 0.98);
}

// ---- rendering -----------------------------------------------------------------------------

class Render : public ::testing::Test {
 protected:
  void SetUp() override {
    auto t = load_assets(data_dir().string(), "textures", 2048);
    ASSERT_TRUE(t) << t.error().message;
    textures = *t;
    auto b = load_assets(data_dir().string(), "backgrounds", 2048);
    ASSERT_TRUE(b) << b.error().message;
    backgrounds = *b;
    auto s = load_object_pool(data_dir().string(), "test");
    ASSERT_TRUE(s) << s.error().message;
    sprites = *s;
    auto d = load_object_pool(data_dir().string(), "distractor");
    ASSERT_TRUE(d) << d.error().message;
    distractors = *d;
  }
  // A frame with flat lighting and no camera effects, grey table, dark background.
  FrameSpec flat_frame(const WorkspaceParams& p) const {
    FrameSpec s = sample_frame(p, 0, 2, 2, static_cast<int>(sprites.size()));
    s.pose = grid_pose(13);  // pan 0, tilt 45
    s.texture = 1;
    s.background = 1;
    s.spots.clear();
    s.ambient = 0.8;
    s.ambient_colour = {1, 1, 1};
    s.grad_x = s.grad_y = 0;
    s.brightness = s.temperature = s.vignetting = s.noise_sigma = s.blur_sigma_px = 0;
    s.contrast = 1;
    s.arms.clear();
    s.objects.clear();
    return s;
  }
  std::vector<ImageAsset> textures, backgrounds;
  std::vector<Sprite> sprites, distractors;
};

// Pixels whose channel c exceeds both others by more than thr.
cv::Mat dominant(const cv::Mat& rgb, int c, int thr) {
  cv::Mat m(rgb.size(), CV_8UC1, cv::Scalar(0));
  for (int y = 0; y < rgb.rows; ++y) {
    for (int x = 0; x < rgb.cols; ++x) {
      const cv::Vec3b v = rgb.at<cv::Vec3b>(y, x);
      const int o = std::max(v[(c + 1) % 3], v[(c + 2) % 3]);
      if (v[c] - o > thr) m.at<uchar>(y, x) = 255;
    }
  }
  return m;
}

void expect_box_near(const ObjectBox& b, const cv::Rect& r, int tol) {
  EXPECT_NEAR(b.x, r.x, tol);
  EXPECT_NEAR(b.y, r.y, tol);
  EXPECT_NEAR(b.x + b.w, r.x + r.width, tol);
  EXPECT_NEAR(b.y + b.h, r.y + r.height, tol);
}

TEST_F(Render, GroundTruthBoxesAreTheVisiblePixelBoxes) {
  WorkspaceParams p;
  p.split = Split::kTest;
  p.width = 640;
  p.height = 480;
  const WorkspaceRenderer r(p, &textures, &backgrounds, &sprites, &distractors);
  FrameSpec s = flat_frame(p);
  Placement green{2, 0.05, 0.42, 0.05, 0, {1, 1, 1}};  // fully under the blue square: dropped
  Placement red{0, -0.06, 0.40, 0.20, 0, {1, 1, 1}};   // partly under the blue square
  Placement blue{1, 0.05, 0.42, 0.12, 0, {1, 1, 1}};   // on top
  s.objects = {green, red, blue};
  const RenderedFrame f = r.render(s, true);
  ASSERT_EQ(f.boxes.size(), 2u);
  EXPECT_EQ(f.boxes[0].sprite, 0);
  EXPECT_EQ(f.boxes[1].sprite, 1);
  // The kept objects' boxes are the boxes of the pixels that show their colour.
  const cv::Mat red_px = dominant(f.rgb, 0, 102), blue_px = dominant(f.rgb, 2, 102);
  expect_box_near(f.boxes[0], cv::boundingRect(red_px), 1);
  expect_box_near(f.boxes[1], cv::boundingRect(blue_px), 1);
  EXPECT_LT(f.boxes[0].visible_pixels, f.boxes[0].total_pixels);  // occluded
  EXPECT_EQ(f.boxes[1].visible_pixels, f.boxes[1].total_pixels);
  // The dropped object is not pasted either.
  EXPECT_EQ(cv::countNonZero(dominant(f.rgb, 1, 60)), 0);
  // Each box is exactly the bounding box of its visible-pixel mask; masks are disjoint.
  ASSERT_EQ(f.visible_masks.size(), 2u);
  for (std::size_t k = 0; k < 2; ++k) {
    const cv::Rect bb = cv::boundingRect(f.visible_masks[k]);
    EXPECT_EQ(cv::Rect(f.boxes[k].x, f.boxes[k].y, f.boxes[k].w, f.boxes[k].h), bb);
    EXPECT_EQ(cv::countNonZero(f.visible_masks[k]), f.boxes[k].visible_pixels);
  }
  cv::Mat both;
  cv::bitwise_and(f.visible_masks[0], f.visible_masks[1], both);
  EXPECT_EQ(cv::countNonZero(both), 0);
}

TEST_F(Render, ArmsOccludeObjectsAndDropThemBelowAQuarter) {
  WorkspaceParams p;
  p.split = Split::kTest;
  p.width = 640;
  p.height = 480;
  const WorkspaceRenderer r(p, &textures, &backgrounds, &sprites, &distractors);
  FrameSpec s = flat_frame(p);
  s.objects = {Placement{0, 0.0, 0.45, 0.10, 0, {1, 1, 1}}};
  const RenderedFrame clear = r.render(s, true);
  ASSERT_EQ(clear.boxes.size(), 1u);
  // A thick white capsule between the camera and the object (0.5 cm above the table).
  ArmChain arm;
  arm.joints = {{-0.9, 0.37, 0.065}, {-0.3, 0.37, 0.065}, {0.2, 0.37, 0.065}};
  arm.radius = {0.06, 0.06};
  arm.albedo = {0.9, 0.9, 0.9};
  s.arms = {arm};
  const RenderedFrame covered = r.render(s, true);
  EXPECT_TRUE(covered.boxes.empty());
  EXPECT_EQ(cv::countNonZero(covered.mask != clear.mask), 0);  // the mask ignores occluders
  EXPECT_EQ(cv::countNonZero(dominant(covered.rgb, 0, 60)), 0);
  // A thin one over the object's upper part: kept, with a box that shrinks to the visible rows.
  arm.joints = {{-0.9, 0.45, 0.03}, {0.3, 0.45, 0.03}};
  arm.radius = {0.02};
  s.arms = {arm};
  const RenderedFrame part = r.render(s, true);
  ASSERT_EQ(part.boxes.size(), 1u);
  EXPECT_LT(part.boxes[0].visible_pixels, clear.boxes[0].visible_pixels);
  expect_box_near(part.boxes[0], cv::boundingRect(dominant(part.rgb, 0, 102)), 1);
  EXPECT_EQ(part.boxes[0].total_pixels, clear.boxes[0].total_pixels);
}

TEST_F(Render, TableTextureShowsExactlyInsideTheTableMask) {
  WorkspaceParams p;
  p.width = 320;
  p.height = 240;
  const WorkspaceRenderer r(p, &textures, &backgrounds, &sprites, &distractors);
  FrameSpec s = flat_frame(p);  // grey table (~102), dark background (~24)
  for (int cell : {0, 13, 27}) {
    s.pose = grid_pose(cell);
    const RenderedFrame f = r.render(s);
    cv::Mat grey;
    cv::cvtColor(f.rgb, grey, cv::COLOR_RGB2GRAY);
    const cv::Mat bright = grey > 63;
    EXPECT_GT(iou(bright, f.mask), 0.99) << cell;
  }
}

TEST_F(Render, DistractorsAreFixedOnTheTable) {
  WorkspaceParams p;
  p.variant = Variant::kDistractors;
  p.width = 320;
  p.height = 240;
  const WorkspaceRenderer with(p, &textures, &backgrounds, &sprites, &distractors);
  p.variant = Variant::kPlain;
  const WorkspaceRenderer without(p, &textures, &backgrounds, &sprites, &distractors);
  FrameSpec s = flat_frame(p);
  const auto layout = distractor_layout(6);
  ASSERT_EQ(layout.size(), 6u);
  for (int cell : {5, 13, 22}) {
    s.pose = grid_pose(cell);
    const RenderedFrame a = with.render(s), b = without.render(s);
    EXPECT_TRUE(a.boxes.empty());  // never in the GT
    EXPECT_EQ(cv::countNonZero(a.mask != b.mask), 0);
    // Each distractor that projects into the image changes the pixels around its projection.
    const auto e = without.rig().extrinsics(s.pose);
    cv::Mat diff;
    cv::absdiff(a.rgb, b.rgb, diff);
    cv::cvtColor(diff, diff, cv::COLOR_RGB2GRAY);
    int seen = 0;
    for (const auto& d : layout) {
      const Eigen::Vector2d uv = without.camera().project(e.to_camera({d.x, d.y, 0}));
      if (uv.x() < 3 || uv.y() < 3 || uv.x() > 317 || uv.y() > 237) continue;
      ++seen;
      EXPECT_GT(diff.at<uchar>(static_cast<int>(uv.y()), static_cast<int>(uv.x())), 20)
          << "cell " << cell << " distractor " << d.sprite;
    }
    EXPECT_GT(seen, 0) << cell;
  }
}

TEST_F(Render, SameSpecSameImage) {
  WorkspaceParams p;
  p.split = Split::kTest;
  p.width = 320;
  p.height = 240;
  const WorkspaceRenderer r(p, &textures, &backgrounds, &sprites, &distractors);
  for (int i = 0; i < 6; ++i) {
    const FrameSpec s = sample_frame(p, i, 2, 2, static_cast<int>(sprites.size()));
    const RenderedFrame a = r.render(s), b = r.render(s);
    EXPECT_EQ(cv::countNonZero(cv::Mat(a.rgb != b.rgb).reshape(1)), 0);
  }
  // Frames of one test scene share the arrangement; the next scene differs.
  const auto s0 = sample_frame(p, 0, 2, 2, 5), s4 = sample_frame(p, 4, 2, 2, 5);
  const auto s5 = sample_frame(p, 5, 2, 2, 5);
  ASSERT_EQ(s0.objects.size(), s4.objects.size());
  for (std::size_t k = 0; k < s0.objects.size(); ++k) EXPECT_EQ(s0.objects[k].x, s4.objects[k].x);
  EXPECT_NE(s0.grid_cell, s4.grid_cell);
  EXPECT_NE(s0.scene, s5.scene);
  EXPECT_GE(s0.objects.size(), 2u);
  EXPECT_LE(s0.objects.size(), 12u);
}

TEST(SampleFrame, TrainPosesCycleTheGridWithSmallJitter) {
  WorkspaceParams p;
  p.seed = 42;
  std::set<int> arms;
  for (int i = 0; i < 3 * kGridCells; ++i) {
    const FrameSpec s = sample_frame(p, i, 3, 4, 0);
    EXPECT_EQ(s.grid_cell, i % kGridCells);
    const HeadPose g = grid_pose(s.grid_cell);
    EXPECT_LE(std::abs(s.pose.pan_deg - g.pan_deg), 1.5);
    EXPECT_LE(std::abs(s.pose.tilt_deg - g.tilt_deg), 1.0);
    EXPECT_TRUE(s.objects.empty());
    EXPECT_GE(s.background, 0);
    EXPECT_LT(s.background, 4);
    EXPECT_EQ(s.texture, 0);  // the workspace's table
    arms.insert(static_cast<int>(s.arms.size()));
  }
  EXPECT_EQ(arms, (std::set<int>{0, 1, 2}));
  p.texture = -1;  // --texture random
  std::set<int> tex;
  for (int i = 0; i < 40; ++i) tex.insert(sample_frame(p, i, 3, 4, 0).texture);
  EXPECT_EQ(tex.size(), 3u);
}

// ---- CLI -----------------------------------------------------------------------------------

TEST(WorkspaceCli, SameSeedSameBytesDifferentSeedDifferentImagesAndResume) {
  const fs::path a = fresh_dir("a"), b = fresh_dir("b"), c = fresh_dir("c");
  const std::string common =
      cli() + " --split test --count 6 --resolution 160x120 --data " + data_dir().string();
  ASSERT_EQ(run_command(common + " --seed 5 --out " + a.string()).exit_code, 0);
  ASSERT_EQ(run_command(common + " --seed 5 --threads 2 --out " + b.string()).exit_code, 0);
  ASSERT_EQ(run_command(common + " --seed 6 --out " + c.string()).exit_code, 0);
  int differ = 0;
  for (int i = 0; i < 6; ++i) {
    char name[16];
    std::snprintf(name, sizeof name, "%06d.png", i);
    for (const char* sub : {"images", "table_masks"}) {
      const std::string fa = read_bytes(a / sub / name);
      ASSERT_FALSE(fa.empty()) << (a / sub / name);
      EXPECT_EQ(fa, read_bytes(b / sub / name)) << sub << "/" << name;
    }
    differ += read_bytes(a / "images" / name) != read_bytes(c / "images" / name);
  }
  EXPECT_EQ(differ, 6);
  EXPECT_EQ(read_bytes(a / "gt.json"), read_bytes(b / "gt.json"));
  EXPECT_EQ(read_bytes(a / "manifest.json"), read_bytes(b / "manifest.json"));
  // Resume: a removed image comes back byte-identical, the others are skipped.
  const std::string before = read_bytes(a / "images" / "000003.png");
  fs::remove(a / "images" / "000003.png");
  const auto rerun = run_command(common + " --seed 5 --out " + a.string());
  ASSERT_EQ(rerun.exit_code, 0) << rerun.output;
  EXPECT_NE(rerun.output.find("1 rendered, 5 skipped"), std::string::npos) << rerun.output;
  EXPECT_EQ(read_bytes(a / "images" / "000003.png"), before);
  EXPECT_EQ(read_bytes(a / "gt.json"), read_bytes(b / "gt.json"));
  // Other parameters into the same directory are refused.
  const auto other = run_command(common + " --seed 9 --out " + a.string());
  EXPECT_EQ(other.exit_code, 1);
  EXPECT_NE(other.output.find("other parameters"), std::string::npos) << other.output;
  for (const auto& d : {a, b, c}) fs::remove_all(d);
}

TEST(WorkspaceCli, WritesImagesMasksManifestAndCocoGroundTruth) {
  const fs::path out = fresh_dir("gt");
  const auto r =
      run_command(cli() + " --split test --variant distractors --count 10 --seed 3 " +
                  "--resolution 320x240 --data " + data_dir().string() + " --out " + out.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  nlohmann::json gt = nlohmann::json::parse(read_bytes(out / "gt.json"));
  nlohmann::json man = nlohmann::json::parse(read_bytes(out / "manifest.json"));
  ASSERT_EQ(gt["images"].size(), 10u);
  ASSERT_EQ(man["images"].size(), 10u);
  EXPECT_EQ(man["params"]["variant"], "distractors");
  std::set<int> cat_ids;
  for (const auto& c : gt["categories"]) {
    cat_ids.insert(c["id"].get<int>());
    EXPECT_EQ(c["name"].get<std::string>().rfind("distractor", 0), std::string::npos);
  }
  ASSERT_GT(gt["annotations"].size(), 5u);
  std::size_t manifest_objects = 0;
  for (const auto& e : man["images"]) {
    manifest_objects += e["objects"].size();
    const cv::Mat img = cv::imread((out / e["file"].get<std::string>()).string());
    const cv::Mat mask =
        cv::imread((out / e["table_mask"].get<std::string>()).string(), cv::IMREAD_UNCHANGED);
    ASSERT_EQ(img.size(), cv::Size(320, 240));
    ASSERT_EQ(mask.type(), CV_8UC1);
    EXPECT_EQ(cv::countNonZero((mask != 0) & (mask != 255)), 0);
    EXPECT_TRUE(e.contains("pose") && e.contains("lighting") && e.contains("seed") &&
                e.contains("texture") && e.contains("background"));
  }
  EXPECT_EQ(manifest_objects, gt["annotations"].size());
  for (const auto& a : gt["annotations"]) {
    EXPECT_TRUE(cat_ids.count(a["category_id"].get<int>()));
    const auto bb = a["bbox"];
    EXPECT_GE(bb[0].get<int>(), 0);
    EXPECT_GE(bb[1].get<int>(), 0);
    EXPECT_LE(bb[0].get<int>() + bb[2].get<int>(), 320);
    EXPECT_LE(bb[1].get<int>() + bb[3].get<int>(), 240);
    EXPECT_GT(a["area"].get<int>(), 0);
    EXPECT_LE(a["area"].get<int>(), bb[2].get<int>() * bb[3].get<int>());
    EXPECT_EQ(a["iscrowd"], 0);
  }
  fs::remove_all(out);
}

TEST(WorkspaceCli, ImagesAreWrittenInRgbOrder) {
  // The PNG, decoded (BGR) and swapped to RGB, equals the library's RGB frame.
  const fs::path out = fresh_dir("rgb");
  const auto r = run_command(cli() + " --count 2 --seed 1 --resolution 96x72 --texture grey.png " +
                             "--data " + data_dir().string() + " --out " + out.string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  auto t = load_assets(data_dir().string(), "textures", 2048);
  auto b = load_assets(data_dir().string(), "backgrounds", 2048);
  ASSERT_TRUE(t && b);
  WorkspaceParams p;
  p.width = 96;
  p.height = 72;
  p.seed = 1;
  p.texture = 1;
  const WorkspaceRenderer ren(p, &*t, &*b, nullptr, nullptr);
  for (int i = 0; i < 2; ++i) {
    const RenderedFrame f = ren.render(sample_frame(p, i, 2, 2, 0));
    char name[16];
    std::snprintf(name, sizeof name, "%06d.png", i);
    cv::Mat bgr = cv::imread((out / "images" / name).string()), rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    EXPECT_EQ(cv::countNonZero(cv::Mat(rgb != f.rgb).reshape(1)), 0) << name;
  }
  fs::remove_all(out);
}

TEST(WorkspaceCli, BadOptionsExit2MissingDataExit1) {
  const fs::path out = fresh_dir("bad");
  const std::string d = " --data " + data_dir().string() + " --out " + out.string();
  for (const std::string& args :
       {std::string("--count 2 --split val"), std::string("--count 2 --variant foo"),
        std::string("--count 0"), std::string("--count 2 --resolution 640"),
        std::string("--count 2 --resolution 8x8"), std::string("--count 2 --threads 0"),
        std::string("--count 2 --texture nope.png"), std::string("--count 2 --bogus 1"),
        std::string("--split train")}) {
    const auto r = run_command(cli() + " " + args + d);
    EXPECT_EQ(r.exit_code, 2) << args << "\n" << r.output;
  }
  EXPECT_EQ(run_command(cli() + " --count 2").exit_code, 2);  // no --out
  const auto missing =
      run_command(cli() + " --count 2 --data " + out.string() + "/nodata --out " + out.string());
  EXPECT_EQ(missing.exit_code, 1);
  EXPECT_NE(missing.output.find("nodata/textures/textures.json"), std::string::npos)
      << missing.output;
  fs::remove_all(out);
}

// anomnovic-train localize --init: a bad starting config stops the tuner before any work, with
// the file and the problem named.
TEST(LocalizeCli, BadInitExits2NamingTheFile) {
  const fs::path out = fresh_dir("init");
  fs::create_directories(out);
  const std::string tool = std::string(ANOMNOVIC_TRAIN_PATH) + " localize --mae " + out.string() +
                           " --set " + out.string() + " --out " + (out / "l.json").string();
  const std::string bad = (out / "bad.json").string();
  std::ofstream(bad) << R"({"rescore": {"weights": {"size": 1}}})";
  auto r = run_command(tool + " --init " + bad);
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("--init: " + bad), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("unknown feature \"size\""), std::string::npos) << r.output;
  r = run_command(tool + " --init " + (out / "none.json").string());
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("none.json: cannot open"), std::string::npos) << r.output;
  EXPECT_FALSE(fs::exists(out / "l.json"));
  fs::remove_all(out);
}

// --min-spacing: every pair of a scene's objects is at least min_spacing * mean size apart on
// the table; without it (the default, the shipped models' test sets) some pairs are closer.
TEST(WorkspaceScenes, MinSpacingKeepsObjectsApart) {
  auto closest = [](const FrameSpec& s) {
    double worst = 1e9;  // smallest distance / (mean size)
    for (std::size_t a = 0; a < s.objects.size(); ++a) {
      for (std::size_t b = a + 1; b < s.objects.size(); ++b) {
        const auto& p = s.objects[a];
        const auto& q = s.objects[b];
        worst = std::min(worst, std::hypot(p.x - q.x, p.y - q.y) / (0.5 * (p.size_m + q.size_m)));
      }
    }
    return worst;
  };
  WorkspaceParams p;
  p.split = Split::kTest;
  p.seed = 3;
  double worst_default = 1e9, worst_spaced = 1e9;
  std::size_t n_default = 0, n_spaced = 0;
  for (int i = 0; i < 200; i += 5) {  // one frame per scene
    const FrameSpec a = sample_frame(p, i, 2, 2, 50);
    worst_default = std::min(worst_default, closest(a));
    n_default += a.objects.size();
    WorkspaceParams q = p;
    q.min_spacing = 0.75;
    const FrameSpec b = sample_frame(q, i, 2, 2, 50);
    worst_spaced = std::min(worst_spaced, closest(b));
    n_spaced += b.objects.size();
  }
  EXPECT_GE(worst_spaced, 0.75);
  EXPECT_LT(worst_default, 0.75);
  // The constraint rejects positions, it does not empty the scenes.
  EXPECT_GT(n_spaced, n_default * 8 / 10);
}
