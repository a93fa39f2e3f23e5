// tools/box_breakdown.py (where class-agnostic AP goes) on a hand-made scene with one box of
// every category, and its error for a detection of an image that is not in the GT.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

#include "run_command.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

void write(const fs::path& p, const std::string& text) { std::ofstream(p) << text; }

TEST(BoxBreakdown, CountsEveryCategory) {
  const fs::path dir =
      fs::temp_directory_path() / ("anomnovic_breakdown_" + std::to_string(getpid()));
  fs::create_directories(dir);
  // GT image id 7 ("a.png"); detect numbered it 1. Five 10 x 10 objects in a row.
  write(dir / "gt.json", R"({"images": [{"id": 7, "file_name": "images/a.png"}],
    "annotations": [
      {"id": 1, "image_id": 7, "bbox": [0, 0, 10, 10]},
      {"id": 2, "image_id": 7, "bbox": [100, 0, 10, 10]},
      {"id": 3, "image_id": 7, "bbox": [200, 0, 10, 10]},
      {"id": 4, "image_id": 7, "bbox": [300, 0, 10, 10]},
      {"id": 5, "image_id": 7, "bbox": [400, 0, 10, 10]}],
    "categories": [{"id": 1, "name": "object"}]})");
  write(dir / "dets.images.json", R"({"images": [{"id": 1, "file_name": "a.png"}], "failed": []})");
  // hit (IoU 1); a 20 x 20 box around object 2 (covers it, IoU 0.25: merged); a quarter of
  // object 3 (fragment); a 1-px sliver of object 5 (10 %: missed, IoU 0.1: partial); one far off.
  write(dir / "dets.json", R"([
    {"image_id": 1, "bbox": [0, 0, 10, 10], "score": 0.9},
    {"image_id": 1, "bbox": [95, -5, 20, 20], "score": 0.8},
    {"image_id": 1, "bbox": [200, 0, 5, 5], "score": 0.7},
    {"image_id": 1, "bbox": [400, 0, 1, 10], "score": 0.6},
    {"image_id": 1, "bbox": [1000, 1000, 10, 10], "score": 0.5}])");
  const std::string tool = ANOMNOVIC_BREAKDOWN_TOOL;
  auto r = testing::run_command("python3 '" + tool + "' --gt '" + (dir / "gt.json").string() +
                                "' --dets '" + (dir / "dets.json").string() + "' --json '" +
                                (dir / "out.json").string() + "'");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("objects 5: hit 1 (20%), merged 1 (20%), fragment 1 (20%), missed 2"),
            std::string::npos)
      << r.output;
  nlohmann::json j;
  std::ifstream(dir / "out.json") >> j;
  EXPECT_EQ(j["objects"]["hit"], 1);
  EXPECT_EQ(j["objects"]["merged"], 1);
  EXPECT_EQ(j["objects"]["fragment"], 1);
  EXPECT_EQ(j["objects"]["missed"], 2);
  EXPECT_EQ(j["detections"]["match"], 1);
  EXPECT_EQ(j["detections"]["partial"], 3);
  EXPECT_EQ(j["detections"]["spurious"], 1);

  write(dir / "dets.images.json", R"({"images": [{"id": 1, "file_name": "b.png"}], "failed": []})");
  r = testing::run_command("python3 '" + tool + "' --gt '" + (dir / "gt.json").string() +
                           "' --dets '" + (dir / "dets.json").string() + "'");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find("detections image 'b.png' is not in the GT"), std::string::npos)
      << r.output;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace anomnovic
