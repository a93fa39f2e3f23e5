// `cmake --install` exports a usable package: installs this build's anomnovic_dev component into
// a temporary prefix, configures and builds examples/embed against it with find_package(anomnovic)
// (nothing of the source or build tree on its include or link path; the sanitizer flags of an
// ANOMNOVIC_SANITIZE build, which the static libraries need), runs it on a random MAE
// model and checks it gives exactly the boxes `anomnovic detect` gives for the same image.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "random_mae.hpp"
#include "run_command.hpp"
#include "test_frames.hpp"

namespace {

namespace fs = std::filesystem;
using anomnovic::testing::run_command;

std::string slurp(const std::string& path) {
  std::ifstream in(path);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

// A 200 x 150 PPM: noise with a bright block, so the random model finds something.
void write_image(const std::string& path) {
  const int w = 200, h = 150;
  std::vector<unsigned char> px(static_cast<std::size_t>(w) * h * 3);
  std::mt19937 rng(11);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      unsigned char* p = &px[(static_cast<std::size_t>(y) * w + x) * 3];
      const bool blob = x > 60 && x < 110 && y > 40 && y < 90;
      p[0] = blob ? 250 : static_cast<unsigned char>(rng() % 64 + 96);
      p[1] = blob ? 20 : static_cast<unsigned char>(rng() % 64 + 96);
      p[2] = static_cast<unsigned char>(rng() % 64 + 80);
    }
  }
  std::ofstream o(path, std::ios::binary);
  o << "P6\n" << w << " " << h << "\n255\n";
  o.write(reinterpret_cast<const char*>(px.data()), static_cast<std::streamsize>(px.size()));
}

struct Box {
  double x, y, w, h, score;
};

class InstallTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = (fs::temp_directory_path() / ("anomnovic_install_" + std::to_string(getpid()))).string();
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  std::string dir_;
};

TEST_F(InstallTest, ExamplesEmbedBuildsAgainstTheInstalledPackageAndMatchesDetect) {
  const std::string cmake = ANOMNOVIC_CMAKE_COMMAND;
  const std::string prefix = dir_ + "/prefix";
  auto r = run_command("'" + cmake + "' --install '" + ANOMNOVIC_BUILD_DIR + "' --prefix '" +
                       prefix + "' --component anomnovic_dev");
  ASSERT_EQ(r.exit_code, 0) << r.output;

  // What the package holds: config + version file, the pipeline headers, no DDS headers.
  std::string config_dir;
  for (const auto& e : fs::recursive_directory_iterator(prefix)) {
    if (e.path().filename() == "anomnovicConfig.cmake") config_dir = e.path().parent_path();
  }
  ASSERT_FALSE(config_dir.empty()) << "no anomnovicConfig.cmake under the prefix\n" << r.output;
  EXPECT_TRUE(fs::exists(config_dir + "/anomnovicConfigVersion.cmake"));
  EXPECT_TRUE(fs::exists(config_dir + "/anomnovicTargets.cmake"));
  EXPECT_NE(slurp(config_dir + "/anomnovicConfigVersion.cmake").find(ANOMNOVIC_VERSION),
            std::string::npos);
  EXPECT_TRUE(fs::exists(prefix + "/include/anomnovic/component/pipeline.hpp"));
  EXPECT_TRUE(fs::exists(prefix + "/include/anomnovic/runtime/mae.hpp"));
  EXPECT_TRUE(fs::exists(prefix + "/include/anomnovic/kernels/kernels.hpp"));
  EXPECT_FALSE(fs::exists(prefix + "/include/anomnovic/component/dds_node.hpp"));
  // The exported targets must not point back into the source or build tree.
  std::string targets;
  for (const auto& e : fs::directory_iterator(config_dir)) {
    if (e.path().filename().string().rfind("anomnovicTargets", 0) == 0) {
      targets += slurp(e.path().string());
    }
  }
  EXPECT_EQ(targets.find(ANOMNOVIC_SOURCE_DIR), std::string::npos) << targets;
  EXPECT_NE(targets.find("anomnovic::pipeline"), std::string::npos);

  // Configure and build examples/embed against the prefix only.
  const std::string build = dir_ + "/build";
  r = run_command(
      "'" + cmake + "' -S '" + ANOMNOVIC_EXAMPLE_DIR + "' -B '" + build + "' -G '" +
      ANOMNOVIC_CMAKE_GENERATOR + "' -DCMAKE_BUILD_TYPE=Release -DCMAKE_CXX_COMPILER='" +
      ANOMNOVIC_CXX_COMPILER + "' -DCMAKE_PREFIX_PATH='" + prefix + "' -DCMAKE_CXX_FLAGS='" +
      ANOMNOVIC_EXAMPLE_FLAGS + "' -DCMAKE_EXE_LINKER_FLAGS='" + ANOMNOVIC_EXAMPLE_FLAGS + "'");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(slurp(build + "/CMakeCache.txt").find("anomnovic_DIR:PATH=" + config_dir),
            std::string::npos)
      << "find_package(anomnovic) did not take the installed package";
  r = run_command("'" + cmake + "' --build '" + build + "'");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const std::string exe = build + "/anomnovic_embed";
  ASSERT_TRUE(fs::exists(exe));

  // A random 64 px MAE with loose thresholds (localize.json, read by both programs).
  const anomnovic::runtime::MaeConfig c = anomnovic::testing::tiny_mae_config();
  const std::string model = dir_ + "/model";
  ASSERT_TRUE(anomnovic::testing::write_random_mae(c, model, 3));
  std::ofstream(model + "/localize.json")
      << R"({"table_threshold": 0.3, "anomaly_threshold": 0.3, "recon_threshold": 0.3,)"
      << R"( "min_area": 4})"
      << "\n";
  const std::string image = dir_ + "/frame.ppm";
  write_image(image);

  r = run_command("'" + exe + "' '" + model + "' '" + image + "'");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find(": 200 x 150, "), std::string::npos) << r.output;
  std::vector<Box> embed;
  std::istringstream lines(r.output);
  for (std::string line; std::getline(lines, line);) {
    if (line.rfind("box ", 0) != 0) continue;
    std::istringstream f(line.substr(4));
    Box b{};
    ASSERT_TRUE(f >> b.x >> b.y >> b.w >> b.h >> b.score) << line;
    embed.push_back(b);
  }
  ASSERT_FALSE(embed.empty()) << "no boxes: the comparison would be void\n" << r.output;

  // The same image through `anomnovic detect` (one thread, the model's localize.json).
  r = run_command(std::string("'") + ANOMNOVIC_CLI_PATH + "' detect --mae '" + model +
                  "' --image '" + image + "' --out '" + dir_ + "/dets.json'");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const nlohmann::json dets = nlohmann::json::parse(slurp(dir_ + "/dets.json"));
  ASSERT_EQ(dets.size(), embed.size()) << dets.dump();
  for (std::size_t i = 0; i < embed.size(); ++i) {
    const auto& bb = dets[i]["bbox"];
    const double want[5] = {bb[0], bb[1], bb[2], bb[3], dets[i]["score"]};
    const double got[5] = {embed[i].x, embed[i].y, embed[i].w, embed[i].h, embed[i].score};
    for (int k = 0; k < 5; ++k) {
      EXPECT_NEAR(got[k], want[k], 1e-5 * std::max(1.0, std::abs(want[k])))
          << "box " << i << " field " << k;
    }
  }

  // Errors: a missing model is named; bad arguments exit 2.
  r = run_command("'" + exe + "' '" + dir_ + "/no-such-model' '" + image + "'");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("no-such-model"), std::string::npos) << r.output;
  r = run_command("'" + exe + "' '" + model + "' '" + image + "' 0");
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("THREADS"), std::string::npos) << r.output;
  r = run_command("'" + exe + "' '" + model + "' '" + dir_ + "/missing.png'");
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("missing.png"), std::string::npos) << r.output;
}

}  // namespace
