// Tests of the object pool loader (training/object_pool.hpp): (a) its error cases on small
// hand-made data dirs, (b) the real data dir written by tools/fetch_data.sh (ANOMNOVIC_DATA_DIR):
// split sizes, disjoint names, every sprite decodes, textures and backgrounds decode.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <set>
#include <string>

#include "anomnovic/training/object_pool.hpp"

namespace anomnovic::training {
namespace {

namespace fs = std::filesystem;

// A fresh data dir under the system temp dir, removed at the end of the test.
class TempData : public ::testing::Test {
 protected:
  void SetUp() override {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::temp_directory_path() / (std::string("anomnovic_object_pool_") + info->name() + "_" +
                                        std::to_string(static_cast<long>(::getpid())));
    fs::remove_all(dir_);
    fs::create_directories(dir_ / "objects");
  }
  void TearDown() override { fs::remove_all(dir_); }

  void write_index(const std::string& text) {
    std::ofstream(dir_ / "objects" / "objects.json") << text;
  }
  // A 16x16 image: alpha 255 inside [4, 12) x [2, 6) (rows x cols), 0 elsewhere.
  void write_sprite(const std::string& file, int channels = 4, bool zero_alpha = false) {
    cv::Mat m(16, 16, CV_8UC(channels), cv::Scalar::all(0));
    if (channels == 4 && !zero_alpha) {
      m(cv::Rect(2, 4, 4, 8)).setTo(cv::Scalar(10, 20, 30, 255));
    }
    ASSERT_TRUE(cv::imwrite((dir_ / "objects" / file).string(), m));
  }
  static std::string entry(const std::string& id, const std::string& split = "train",
                           const std::string& file = "a.png") {
    return R"({"id": ")" + id + R"(", "name": "coffee mug", "file": ")" + file +
           R"(", "source": "test", "license": "CC0-1.0", "split": ")" + split + R"("})";
  }
  std::string error_of(const std::string& split = "") {
    auto r = load_object_pool(dir_.string(), split);
    if (r) return "(no error)";
    return r.error().message;
  }

  fs::path dir_;
};

TEST_F(TempData, LoadsAndCropsToAlpha) {
  write_sprite("a.png");
  write_index(R"({"version": 1, "objects": [)" + entry("a") + "]}");
  auto r = load_object_pool(dir_.string(), "train");
  ASSERT_TRUE(r) << r.error().message;
  ASSERT_EQ(r->size(), 1u);
  const Sprite& s = (*r)[0];
  EXPECT_EQ(s.id, "a");
  EXPECT_EQ(s.name, "coffee mug");
  EXPECT_EQ(s.rgba.type(), CV_8UC4);
  EXPECT_EQ(s.rgba.cols, 4);
  EXPECT_EQ(s.rgba.rows, 8);
  // Written as BGRA (10, 20, 30); read back as RGBA.
  EXPECT_EQ(s.rgba.at<cv::Vec4b>(0, 0), cv::Vec4b(30, 20, 10, 255));
}

TEST_F(TempData, MissingIndexNamesFileAndFetchScript) {
  const std::string e = error_of();
  EXPECT_NE(e.find("objects.json: cannot open"), std::string::npos) << e;
  EXPECT_NE(e.find("tools/fetch_data.sh"), std::string::npos) << e;
}

TEST_F(TempData, BadJson) {
  write_index(R"({"version": 1, "objects": [)");
  const std::string e = error_of();
  EXPECT_NE(e.find("objects.json: not valid JSON"), std::string::npos) << e;
}

TEST_F(TempData, NoObjectsArray) {
  write_index(R"({"version": 1, "items": []})");
  const std::string e = error_of();
  EXPECT_NE(e.find("\"objects\" array"), std::string::npos) << e;
}

TEST_F(TempData, MissingField) {
  write_sprite("a.png");
  write_index(R"({"objects": [{"id": "a", "file": "a.png", "source": "s", "license": "l",)"
              R"( "split": "train"}]})");
  const std::string e = error_of();
  EXPECT_NE(e.find("objects[0]: missing or empty string field \"name\""), std::string::npos) << e;
}

TEST_F(TempData, EmptyField) {
  write_sprite("a.png");
  write_index(
      R"({"objects": [{"id": "a", "name": "mug", "file": "a.png", "source": "s", "license": "",)"
      R"( "split": "train"}]})");
  const std::string e = error_of();
  EXPECT_NE(e.find("field \"license\""), std::string::npos) << e;
}

TEST_F(TempData, UnknownSplitInEntryAndInRequest) {
  write_sprite("a.png");
  write_index(R"({"objects": [)" + entry("a", "val") + "]}");
  std::string e = error_of();
  EXPECT_NE(e.find("objects[0]: unknown split 'val'"), std::string::npos) << e;
  e = error_of("validation");
  EXPECT_NE(e.find("unknown split 'validation'"), std::string::npos) << e;
}

TEST_F(TempData, DuplicateId) {
  write_sprite("a.png");
  write_index(R"({"objects": [)" + entry("a") + ", " + entry("a", "test") + "]}");
  const std::string e = error_of();
  EXPECT_NE(e.find("objects[1]: duplicate id 'a'"), std::string::npos) << e;
}

TEST_F(TempData, MissingImage) {
  write_index(R"({"objects": [)" + entry("a", "train", "nothere.png") + "]}");
  const std::string e = error_of();
  EXPECT_NE(e.find("nothere.png: cannot read image"), std::string::npos) << e;
}

TEST_F(TempData, ImageWithoutAlpha) {
  write_sprite("rgb.png", 3);
  write_index(R"({"objects": [)" + entry("a", "train", "rgb.png") + "]}");
  const std::string e = error_of();
  EXPECT_NE(e.find("rgb.png: expected 8-bit RGBA, got 3 channels"), std::string::npos) << e;
}

TEST_F(TempData, AllZeroAlpha) {
  write_sprite("clear.png", 4, /*zero_alpha=*/true);
  write_index(R"({"objects": [)" + entry("a", "train", "clear.png") + "]}");
  const std::string e = error_of();
  EXPECT_NE(e.find("clear.png: alpha channel is zero everywhere"), std::string::npos) << e;
}

TEST_F(TempData, EmptySplit) {
  write_sprite("a.png");
  write_index(R"({"objects": [)" + entry("a", "train") + "]}");
  const std::string e = error_of("distractor");
  EXPECT_NE(e.find("no objects in split 'distractor'"), std::string::npos) << e;
}

// ---- The real data dir from tools/fetch_data.sh.

const std::string kDataDir = ANOMNOVIC_DATA_DIR;

bool have_data() { return fs::exists(fs::path(kDataDir) / "objects" / "objects.json"); }

#define REQUIRE_DATA()                                                                         \
  if (!have_data()) {                                                                          \
    FAIL() << kDataDir << "/objects/objects.json not found: run tools/fetch_data.sh (CI runs " \
           << "it before the tests)";                                                          \
  }

TEST(FetchedData, SplitSizesAndDisjointNames) {
  REQUIRE_DATA();
  std::map<std::string, std::size_t> count;
  std::map<std::string, std::set<std::string>> names;
  std::set<std::string> ids;
  for (const std::string split : {"train", "test", "distractor"}) {
    auto r = load_object_pool(kDataDir, split);
    ASSERT_TRUE(r) << r.error().message;
    count[split] = r->size();
    for (const Sprite& s : *r) {
      EXPECT_EQ(s.split, split);
      EXPECT_TRUE(ids.insert(s.id).second) << "id in two splits: " << s.id;
      names[split].insert(s.name);
      EXPECT_EQ(s.rgba.type(), CV_8UC4) << s.id;
      EXPECT_GT(s.rgba.rows, 0) << s.id;
    }
  }
  EXPECT_EQ(count["train"], 90u);
  EXPECT_GE(count["test"], 60u);
  EXPECT_EQ(count["distractor"], 6u);
  for (const auto& [a, na] : names) {
    for (const auto& [b, nb] : names) {
      if (a >= b) continue;
      for (const auto& n : na)
        EXPECT_FALSE(nb.count(n)) << "'" << n << "' in " << a << " and " << b;
    }
  }
}

TEST(FetchedData, EverySpriteLoads) {
  REQUIRE_DATA();
  std::ifstream in(fs::path(kDataDir) / "objects" / "objects.json");
  const auto j = nlohmann::json::parse(in);
  auto r = load_object_pool(kDataDir, "");
  ASSERT_TRUE(r) << r.error().message;
  EXPECT_EQ(r->size(), j["objects"].size());
  for (const Sprite& s : *r) {
    // Lowercase names, the documented contract of objects.json.
    for (char c : s.name) EXPECT_FALSE(c >= 'A' && c <= 'Z') << s.id << ": " << s.name;
  }
}

// Every file listed in <dir>/<index> under `key` decodes as an 8-bit RGB image.
std::size_t check_rgb_images(const std::string& sub, const std::string& key) {
  const fs::path dir = fs::path(kDataDir) / sub;
  std::ifstream in(dir / (sub + ".json"));
  EXPECT_TRUE(in) << (dir / (sub + ".json")).string() << ": cannot open";
  if (!in) return 0;
  const auto j = nlohmann::json::parse(in);
  std::size_t n = 0;
  for (const auto& e : j.at(key)) {
    for (const char* f : {"file", "source", "license"}) {
      EXPECT_TRUE(e.contains(f) && e[f].is_string() && !e[f].get<std::string>().empty())
          << sub << ".json: entry " << n << " lacks \"" << f << "\"";
    }
    const std::string file = (dir / e.at("file").get<std::string>()).string();
    cv::Mat m = cv::imread(file, cv::IMREAD_UNCHANGED);
    EXPECT_FALSE(m.empty()) << file << ": cannot decode";
    if (!m.empty()) {
      EXPECT_EQ(m.type(), CV_8UC3) << file;
      EXPECT_LE(std::max(m.rows, m.cols), 2560) << file;
    }
    ++n;
  }
  return n;
}

TEST(FetchedData, TexturesDecode) {
  REQUIRE_DATA();
  EXPECT_GE(check_rgb_images("textures", "textures"), 15u);
  std::ifstream in(fs::path(kDataDir) / "textures" / "textures.json");
  const auto j = nlohmann::json::parse(in);
  const std::set<std::string> kinds = {"wood", "marble", "fabric", "stone", "other"};
  for (const auto& t : j["textures"]) EXPECT_TRUE(kinds.count(t.value("kind", ""))) << t.dump();
}

TEST(FetchedData, BackgroundsDecode) {
  REQUIRE_DATA();
  EXPECT_GE(check_rgb_images("backgrounds", "backgrounds"), 8u);
}

TEST(FetchedData, ManifestListsPackages) {
  REQUIRE_DATA();
  std::ifstream in(fs::path(kDataDir) / "MANIFEST.json");
  ASSERT_TRUE(in) << kDataDir << "/MANIFEST.json: cannot open";
  const auto j = nlohmann::json::parse(in);
  EXPECT_GE(j.at("data_version").get<int>(), 1);
  ASSERT_FALSE(j.at("packages").empty());
  for (const auto& p : j["packages"]) {
    for (const char* f : {"name", "version", "source", "license", "used_for"}) {
      EXPECT_TRUE(p.contains(f) && p[f].is_string()) << p.dump();
    }
  }
  EXPECT_TRUE(fs::exists(fs::path(kDataDir) / "LICENSES.md"));
}

}  // namespace
}  // namespace anomnovic::training
