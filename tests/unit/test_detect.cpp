// `anomnovic detect` end to end on a small MAE: COCO results that `anomnovic eval`'s loader
// accepts, boxes inside the frame and on the planted anomaly, the --viz PNG's size, and the
// documented exit codes / messages on bad input with nothing (partially) written.
//
// The model: seeded random weights (write_random_mae) with decoder_pred replaced so that the
// output is known: reconstruction channels 0-2 = 0 (the mean colour), table logit +8 everywhere,
// anomaly logit -8 everywhere. Then S_r = sum_c |I_c| (normalised input), which is ~0.01 on a
// background of the MAE mean colour and > 1 on a white square: exactly one reconstruction-based
// component, at the square.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/component/coco_eval.hpp"
#include "anomnovic/component/detect_command.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "random_mae.hpp"
#include "run_command.hpp"
#include "tiny_classifier.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

using testing::RunResult;

RunResult run_cli(const std::string& args) {
  return testing::run_command(std::string(ANOMNOVIC_CLI_PATH) + " " + args);
}

// Rewrites dir/model.safetensors with decoder_pred set as described at the top.
void plant_known_head(const runtime::MaeConfig& c, const std::string& dir) {
  const std::string path = dir + "/model.safetensors";
  const auto specs = runtime::mae_tensor_specs(c);
  std::vector<std::vector<float>> data(specs.size());
  {
    auto st = runtime::SafeTensors::open(path);
    ASSERT_TRUE(st) << st.error().message;
    for (std::size_t i = 0; i < specs.size(); ++i) {
      std::size_t n = 1;
      for (auto d : specs[i].shape) n *= static_cast<std::size_t>(d);
      data[i].resize(n);
      ASSERT_TRUE(st->read_f32(specs[i].name, specs[i].shape, data[i].data()));
    }
  }
  const int p2 = c.patch_size * c.patch_size;
  for (std::size_t i = 0; i < specs.size(); ++i) {
    if (specs[i].name == "decoder_pred.weight") {
      std::fill(data[i].begin(), data[i].end(), 0.0f);
    } else if (specs[i].name == "decoder_pred.bias") {
      ASSERT_EQ(data[i].size(), static_cast<std::size_t>(p2 * c.out_channels));
      for (int j = 0; j < p2; ++j) {  // channel-fastest patch vectors
        for (int ch = 0; ch < c.out_channels; ++ch) {
          data[i][static_cast<std::size_t>(j * c.out_channels + ch)] =
              ch == 3 ? 8.0f : (ch == 4 ? -8.0f : 0.0f);
        }
      }
    }
  }
  std::vector<runtime::TensorWrite> writes;
  for (std::size_t i = 0; i < specs.size(); ++i) {
    writes.push_back({specs[i].name, runtime::DType::kF32, specs[i].shape, data[i].data()});
  }
  ASSERT_TRUE(runtime::write_safetensors(path, writes));
}

// 64 x 48 frame of the MAE mean colour with a white square [16, 40) x [12, 30), which maps to
// [8, 20) x [8, 20) of the 32 x 32 model input.
cv::Mat square_frame(int x0 = 16, int y0 = 12, int x1 = 40, int y1 = 30) {
  cv::Mat img(48, 64, CV_8UC3, cv::Scalar(104, 116, 124));  // BGR of round(255 * mean)
  cv::rectangle(img, cv::Rect(x0, y0, x1 - x0, y1 - y0), cv::Scalar(255, 255, 255), cv::FILLED);
  return img;
}

bool all_inside(const std::vector<component::CocoDetection>& dets, double w, double h) {
  for (const auto& d : dets) {
    if (d.bbox[0] < 0 || d.bbox[1] < 0 || d.bbox[2] <= 0 || d.bbox[3] <= 0 ||
        d.bbox[0] + d.bbox[2] > w || d.bbox[1] + d.bbox[3] > h) {
      return false;
    }
  }
  return true;
}

std::size_t count_entries(const std::string& dir) {
  std::size_t n = 0;
  for ([[maybe_unused]] const auto& e : fs::directory_iterator(dir)) ++n;
  return n;
}

class DetectTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = (fs::temp_directory_path() / ("anomnovic_detect_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    fs::create_directories(dir_ + "/out");
    config_.image_size = 32;
    config_.patch_size = 8;
    config_.enc_width = 64;
    config_.enc_depth = 1;
    config_.enc_heads = 2;
    config_.dec_width = 32;
    config_.dec_depth = 1;
    config_.dec_heads = 2;
    ASSERT_TRUE(testing::write_random_mae(config_, dir_ + "/model", 11));
    plant_known_head(config_, dir_ + "/model");
    ASSERT_TRUE(cv::imwrite(dir_ + "/frame.png", square_frame()));
  }
  void TearDown() override { fs::remove_all(dir_); }

  // GT with the images of `list_path` (file name <-> id) and one box per image.
  component::CocoGroundTruth gt_from_list(const std::string& list_path,
                                          const std::array<double, 4>& box) {
    std::ifstream f(list_path);
    const nlohmann::json j = nlohmann::json::parse(f);
    component::CocoGroundTruth gt;
    gt.categories.push_back({1, "object"});
    std::int64_t ann = 1;
    for (const auto& im : j.at("images")) {
      gt.images.push_back({im.at("id").get<std::int64_t>(), im.at("file_name")});
      component::CocoAnnotation a;
      a.id = ann++;
      a.image_id = gt.images.back().id;
      a.category_id = 1;
      a.bbox = box;
      a.area = box[2] * box[3];
      gt.annotations.push_back(a);
    }
    return gt;
  }

  std::string dir_;
  runtime::MaeConfig config_;
};

TEST_F(DetectTest, WritesCocoResultsThatEvalLoadsWithTheBoxOnTheAnomaly) {
  const std::string out = dir_ + "/out/dets.json";
  const RunResult r = run_cli("detect --mae " + dir_ + "/model --image " + dir_ +
                              "/frame.png --out " + out + " --viz " + dir_ + "/viz --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  ASSERT_TRUE(fs::exists(dir_ + "/out/dets.images.json"));

  // The images list is the GT's images section; the GT file goes through the real loader.
  const std::array<double, 4> square{16, 12, 24, 18};
  const component::CocoGroundTruth gt0 = gt_from_list(dir_ + "/out/dets.images.json", square);
  ASSERT_EQ(gt0.images.size(), 1u);
  EXPECT_EQ(gt0.images[0].id, 1);
  EXPECT_EQ(gt0.images[0].file_name, "frame.png");
  {
    std::ofstream g(dir_ + "/gt.json");
    g << component::coco_gt_to_json(gt0);
  }
  auto gt = component::load_coco_gt(dir_ + "/gt.json");
  ASSERT_TRUE(gt) << gt.error().message;
  auto dets = component::load_coco_detections(out, *gt);
  ASSERT_TRUE(dets) << dets.error().message;
  ASSERT_GE(dets->size(), 1u);
  EXPECT_TRUE(all_inside(*dets, 64, 48));
  const auto& top = dets->front();  // sorted by score
  EXPECT_EQ(top.image_id, 1);
  ASSERT_TRUE(top.category_id.has_value());
  EXPECT_EQ(*top.category_id, 1);
  EXPECT_EQ(top.noun, "object");
  EXPECT_GT(top.score, 0.0);
  // The square is aligned with the map grid ([8, 20)^2 at 32 px), so its component's box maps
  // back exactly; allow one map pixel (2 frame px in x, 1.5 in y) for the area resize's edge.
  EXPECT_NEAR(top.bbox[0], 16, 2.0);
  EXPECT_NEAR(top.bbox[1], 12, 1.5);
  EXPECT_NEAR(top.bbox[0] + top.bbox[2], 40, 2.0);
  EXPECT_NEAR(top.bbox[1] + top.bbox[3], 30, 1.5);
  const auto res = component::evaluate_coco(*gt, *dets, {.use_cats = false});
  EXPECT_DOUBLE_EQ(res.stats[1], 1.0);  // AP50: the top box matches the only GT
  // And the `anomnovic eval` executable reads the same files.
  const RunResult ev =
      run_cli("eval --gt " + dir_ + "/gt.json --dets " + out + " --class-agnostic");
  EXPECT_EQ(ev.exit_code, 0) << ev.output;
  EXPECT_NE(ev.output.find("IoU=0.50      | area=   all | maxDets=100 ] = 1.000"),
            std::string::npos)
      << ev.output;

  // --viz: one PNG, 3 x 2 panels of 320 x round(320 * 48 / 64) = 240 under 24 px titles.
  const cv::Mat viz = cv::imread(dir_ + "/viz/frame.png", cv::IMREAD_COLOR);
  ASSERT_FALSE(viz.empty());
  EXPECT_EQ(viz.cols, 3 * component::kVizPanelWidth);
  EXPECT_EQ(viz.rows, 2 * (240 + component::kVizTitleHeight));
  EXPECT_EQ(count_entries(dir_ + "/viz"), 1u);                      // no temporary left behind
  if (const char* keep = std::getenv("ANOMNOVIC_TEST_KEEP_VIZ")) {  // to look at it by eye
    fs::copy_file(dir_ + "/viz/frame.png", keep, fs::copy_options::overwrite_existing);
  }
  EXPECT_EQ(count_entries(dir_ + "/out"), 2u);
}

TEST_F(DetectTest, ImagesDirSortsByNameCountsBadFilesAndExits3) {
  fs::create_directories(dir_ + "/imgs");
  ASSERT_TRUE(cv::imwrite(dir_ + "/imgs/b.png", square_frame()));
  ASSERT_TRUE(cv::imwrite(dir_ + "/imgs/a.png", square_frame(0, 0, 24, 24)));
  std::ofstream(dir_ + "/imgs/notes.txt") << "not an image\n";
  std::ofstream(dir_ + "/imgs/.hidden") << "skipped\n";
  const std::string out = dir_ + "/out/dets.json";
  const RunResult r =
      run_cli("detect --mae " + dir_ + "/model --images " + dir_ + "/imgs --out " + out);
  EXPECT_EQ(r.exit_code, 3) << r.output;
  EXPECT_NE(r.output.find("notes.txt"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("1 images failed"), std::string::npos) << r.output;

  std::ifstream f(dir_ + "/out/dets.images.json");
  const nlohmann::json list = nlohmann::json::parse(f);
  ASSERT_EQ(list.at("images").size(), 2u);
  EXPECT_EQ(list["images"][0]["file_name"], "a.png");
  EXPECT_EQ(list["images"][0]["id"], 1);
  EXPECT_EQ(list["images"][1]["file_name"], "b.png");
  EXPECT_EQ(list["images"][1]["id"], 2);
  EXPECT_EQ(list["images"][1]["width"], 64);
  EXPECT_EQ(list["images"][1]["height"], 48);
  ASSERT_EQ(list.at("failed").size(), 1u);
  EXPECT_EQ(list["failed"][0]["file_name"], "notes.txt");
  EXPECT_EQ(list["failed"][0]["id"], 3);

  const component::CocoGroundTruth gt0 =
      gt_from_list(dir_ + "/out/dets.images.json", {16, 12, 24, 18});
  auto dets = component::load_coco_detections(out, gt0);  // every image_id is a listed image
  ASSERT_TRUE(dets) << dets.error().message;
  bool seen[3] = {false, false, false};
  for (const auto& d : *dets) seen[d.image_id] = true;
  EXPECT_TRUE(seen[1] && seen[2]);  // both squares found
  EXPECT_TRUE(all_inside(*dets, 64, 48));
}

TEST_F(DetectTest, UnreadableImageExits1NamingItAndWritesNothing) {
  std::ofstream(dir_ + "/broken.png") << "not a png";
  for (const std::string& img : {dir_ + "/broken.png", dir_ + "/missing.png"}) {
    const RunResult r = run_cli("detect --mae " + dir_ + "/model --image " + img + " --out " +
                                dir_ + "/out/dets.json --viz " + dir_ + "/out/viz");
    EXPECT_EQ(r.exit_code, 1) << r.output;
    EXPECT_NE(r.output.find(img), std::string::npos) << r.output;
    EXPECT_FALSE(fs::exists(dir_ + "/out/dets.json"));
    EXPECT_FALSE(fs::exists(dir_ + "/out/dets.images.json"));
    EXPECT_TRUE(!fs::exists(dir_ + "/out/viz") || count_entries(dir_ + "/out/viz") == 0u);
  }
}

TEST_F(DetectTest, MissingModelDirExits1AndWritesNothing) {
  const RunResult r = run_cli("detect --mae " + dir_ + "/nomodel --image " + dir_ +
                              "/frame.png --out " + dir_ + "/out/dets.json");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find(dir_ + "/nomodel"), std::string::npos) << r.output;
  EXPECT_EQ(count_entries(dir_ + "/out"), 0u);
}

TEST_F(DetectTest, ClassesWithoutClassifierAndBadModeExit2) {
  for (const std::string& opt :
       {"--classes " + dir_ + "/c.txt", "--classifier " + dir_ + " --mode q",
        "--classifier " + dir_ + " --beam 0"}) {
    const RunResult r = run_cli("detect --mae " + dir_ + "/model --image " + dir_ +
                                "/frame.png --out " + dir_ + "/out/dets.json " + opt);
    EXPECT_EQ(r.exit_code, 2) << opt << ": " << r.output;
    EXPECT_EQ(count_entries(dir_ + "/out"), 0u);
  }
}

// --classifier: every box gets a noun of the model's list (category_id = its index + 1) or, with
// --classes, of the class list (category_id = its line index + 1); eval reads the output.
TEST_F(DetectTest, ClassifierWritesNounsThatEvalMatches) {
  const std::string fixtures = ANOMNOVIC_FIXTURES_DIR;
  if (!fs::exists(fixtures + "/novic-decoder/config.json")) GTEST_SKIP() << "no fixtures";
  ASSERT_TRUE(testing::write_tiny_classifier(fixtures, dir_ + "/cls", 3));
  // A second square so that there is more than one box.
  cv::Mat img = square_frame();
  cv::rectangle(img, cv::Rect(48, 34, 10, 10), cv::Scalar(0, 0, 0), cv::FILLED);
  ASSERT_TRUE(cv::imwrite(dir_ + "/frame2.png", img));
  std::ifstream cf(dir_ + "/cls/config.json");
  const nlohmann::json model_nouns = nlohmann::json::parse(cf).at("vocab").at("nouns");

  const std::string base = "detect --mae " + dir_ + "/model --image " + dir_ +
                           "/frame2.png --classifier " + dir_ + "/cls ";
  RunResult r = run_cli(base + "--out " + dir_ + "/out/free.json --viz " + dir_ + "/viz");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  std::ifstream ff(dir_ + "/out/free.json");
  const nlohmann::json free = nlohmann::json::parse(ff);
  ASSERT_GE(free.size(), 1u);
  for (const auto& d : free) {
    const std::string noun = d.at("noun");
    const int cat = d.at("category_id");
    ASSERT_GE(cat, 1);
    ASSERT_LE(cat, static_cast<int>(model_nouns.size()));
    EXPECT_EQ(model_nouns.at(static_cast<std::size_t>(cat - 1)).get<std::string>(), noun);
    EXPECT_GT(d.at("class_prob").get<double>(), 0.0);
    EXPECT_LE(d.at("class_prob").get<double>(), 1.0);
    EXPECT_LT(d.at("class_score").get<double>(), 0.0);
    const double anomaly = d.at("anomaly_score").get<double>();
    EXPECT_DOUBLE_EQ(
        d.at("score").get<double>(),
        static_cast<double>(component::detection_score(
            static_cast<float>(d.at("class_score").get<double>()), static_cast<float>(anomaly))));
    EXPECT_LT(d.at("score").get<double>(), anomaly);
  }
  EXPECT_TRUE(fs::exists(dir_ + "/viz/frame2.png"));

  // Prompted: only class-list names, category_id = 1-based index in the list.
  const std::vector<std::string> classes = {model_nouns.at(5), model_nouns.at(50),
                                            model_nouns.at(77)};
  {
    std::ofstream c(dir_ + "/classes.txt");
    for (const auto& n : classes) c << n << "\n";
  }
  r = run_cli(base + "--classes " + dir_ + "/classes.txt --out " + dir_ + "/out/prompted.json");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  std::ifstream pf(dir_ + "/out/prompted.json");
  const nlohmann::json prompted = nlohmann::json::parse(pf);
  ASSERT_EQ(prompted.size(), free.size());
  for (const auto& d : prompted) {
    const int cat = d.at("category_id");
    ASSERT_GE(cat, 1);
    ASSERT_LE(cat, 3);
    EXPECT_EQ(classes[static_cast<std::size_t>(cat - 1)], d.at("noun").get<std::string>());
  }

  // eval: GT with the classes as categories 1..3 and the best-scored detection's box as an
  // object of its class: the prompted output is matched by category_id, AP50 of that class is 1.
  auto best_of = [](const nlohmann::json& a) {
    std::size_t k = 0;
    for (std::size_t i = 1; i < a.size(); ++i) {
      if (a[i].at("score").get<double>() > a[k].at("score").get<double>()) k = i;
    }
    return a[k];
  };
  const nlohmann::json d0 = best_of(prompted);
  const int c0 = d0.at("category_id");
  nlohmann::json gt{{"images", {{{"id", 1}, {"file_name", "frame2.png"}}}},
                    {"categories", nlohmann::json::array()},
                    {"annotations",
                     {{{"id", 1}, {"image_id", 1}, {"category_id", c0}, {"bbox", d0.at("bbox")}}}}};
  for (int k = 0; k < 3; ++k) {
    gt["categories"].push_back({{"id", k + 1}, {"name", classes[static_cast<std::size_t>(k)]}});
  }
  std::ofstream(dir_ + "/gt.json") << gt.dump();
  r = run_cli("eval --gt " + dir_ + "/gt.json --dets " + dir_ + "/out/prompted.json --json " +
              dir_ + "/eval.json");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  {
    std::ifstream ef(dir_ + "/eval.json");
    const nlohmann::json e = nlohmann::json::parse(ef);
    EXPECT_DOUBLE_EQ(e.at("stats").at("AP50").get<double>(), 1.0) << e.dump();
  }
  // Prompt-free output: its category_id indexes the model's noun list. A GT whose category with
  // that id has another name, and whose category named by the noun has the next id: eval
  // matches the noun (AP50 1), --by-id takes the id (wrong class, AP50 < 1).
  const nlohmann::json f0 = best_of(free);
  const int fc = f0.at("category_id");
  gt["categories"] = {{{"id", fc}, {"name", "zz not a noun"}},
                      {{"id", fc + 1}, {"name", f0.at("noun")}}};
  gt["annotations"][0]["category_id"] = fc + 1;
  gt["annotations"][0]["bbox"] = f0.at("bbox");
  std::ofstream(dir_ + "/gt2.json") << gt.dump();
  for (const bool by_noun : {true, false}) {
    r = run_cli(std::string("eval ") + (by_noun ? "" : "--by-id ") + "--gt " + dir_ +
                "/gt2.json --dets " + dir_ + "/out/free.json --json " + dir_ + "/eval2.json");
    ASSERT_EQ(r.exit_code, 0) << r.output;
    std::ifstream ef(dir_ + "/eval2.json");
    const nlohmann::json e = nlohmann::json::parse(ef);
    if (by_noun) {
      EXPECT_DOUBLE_EQ(e.at("stats").at("AP50").get<double>(), 1.0) << e.dump();
      EXPECT_NE(r.output.find("exact"), std::string::npos) << r.output;
    } else {
      EXPECT_LT(e.at("stats").at("AP50").get<double>(), 1.0) << e.dump();
    }
  }

  // Bad classifier input: exit 1 naming the file, nothing written.
  fs::remove_all(dir_ + "/out");
  fs::create_directories(dir_ + "/out");
  std::ofstream(dir_ + "/bad.txt") << classes[0] << "\nxylophone\n";
  r = run_cli(base + "--classes " + dir_ + "/bad.txt --out " + dir_ + "/out/x.json");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find(dir_ + "/bad.txt:2"), std::string::npos) << r.output;
  r = run_cli("detect --mae " + dir_ + "/model --image " + dir_ + "/frame2.png --classifier " +
              dir_ + "/model --out " + dir_ + "/out/x.json");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find(dir_ + "/model/tower"), std::string::npos) << r.output;
  EXPECT_EQ(count_entries(dir_ + "/out"), 0u);
}

TEST_F(DetectTest, ImagesListPathReplacesJsonExtension) {
  EXPECT_EQ(component::detect_images_list_path("x/dets.json"), "x/dets.images.json");
  EXPECT_EQ(component::detect_images_list_path("x/out"), "x/out.images.json");
}

}  // namespace
}  // namespace anomnovic
