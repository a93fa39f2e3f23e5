// The shipped workspace model end to end, through the user-facing tools only:
// anomnovic-train workspace (fresh held-out test scenes, a seed never used for tuning) ->
// anomnovic detect (models/workspace-mae-s with its localize.json) -> anomnovic eval
// --class-agnostic, asserting AP50 and AP above floors set from the values measured on these 20
// scenes (models/workspace-mae-s/MODEL_CARD.md) minus a margin of about three objects.
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "run_command.hpp"

namespace {

namespace fs = std::filesystem;
using anomnovic::testing::run_command;

// Floors (tests/CMakeLists.txt): the 20 scenes' measured AP50 / AP minus about 0.03 / 0.04.
constexpr double kMinAp50 = ANOMNOVIC_MIN_AP50;
constexpr double kMinAp = ANOMNOVIC_MIN_AP;

TEST(ShippedModel, DetectAndEvalOnFreshTestScenes) {
  const std::string model = ANOMNOVIC_MODEL_DIR;
  const std::string data = ANOMNOVIC_DATA_DIR;
  ASSERT_TRUE(fs::exists(fs::path(model) / "model.safetensors")) << model;
  ASSERT_TRUE(fs::exists(fs::path(model) / "localize.json")) << model;
  ASSERT_TRUE(fs::exists(fs::path(data) / "objects" / "objects.json"))
      << data << " is missing: run tools/fetch_data.sh";
  const fs::path tmp =
      fs::temp_directory_path() / ("anomnovic_shipped_" + std::to_string(getpid()));
  fs::remove_all(tmp);
  fs::create_directories(tmp);
  const std::string set = (tmp / "set").string();
  auto r = run_command(std::string(ANOMNOVIC_TRAIN_PATH) +
                       " workspace --split test --count 20 --seed 777 --data " + data + " --out " +
                       set + " --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const std::string dets = (tmp / "dets.json").string();
  r = run_command(std::string(ANOMNOVIC_CLI_PATH) + " detect --mae " + model + " --images " + set +
                  "/images --out " + dets + " --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  // detect numbers images 1..n by sorted file name; the renderer's GT does the same: check it.
  nlohmann::json gt, listed;
  std::ifstream(set + "/gt.json") >> gt;
  std::ifstream((tmp / "dets.images.json").string()) >> listed;
  ASSERT_EQ(gt["images"].size(), listed["images"].size());
  for (std::size_t i = 0; i < gt["images"].size(); ++i) {
    EXPECT_EQ(gt["images"][i]["id"], listed["images"][i]["id"]);
    EXPECT_EQ(fs::path(gt["images"][i]["file_name"].get<std::string>()).filename().string(),
              listed["images"][i]["file_name"].get<std::string>());
  }
  const std::string eval = (tmp / "eval.json").string();
  r = run_command(std::string(ANOMNOVIC_CLI_PATH) + " eval --gt " + set + "/gt.json --dets " +
                  dets + " --class-agnostic --json " + eval);
  ASSERT_EQ(r.exit_code, 0) << r.output;
  std::printf("%s", r.output.c_str());
  nlohmann::json e;
  std::ifstream(eval) >> e;
  const double ap = e["stats"]["AP"], ap50 = e["stats"]["AP50"];
  std::printf("shipped model on 20 fresh scenes: AP %.4f AP50 %.4f (floors %.2f / %.2f)\n", ap,
              ap50, kMinAp, kMinAp50);
  EXPECT_GE(ap50, kMinAp50);
  EXPECT_GE(ap, kMinAp);

  // The tuner's steps 3-7 (--init the shipped thresholds, --passes 0): it refits the learned
  // score, the variants, the pool model, the box refinement and the ranking on these scenes, and
  // the AP it reports for the config it writes is what detect + eval measure with that file (the
  // tuner's box features and the Localizer's are the same).
  const std::string tuned = (tmp / "tuned.json").string();
  r = run_command(std::string(ANOMNOVIC_TRAIN_PATH) + " localize --mae " + model + " --set " + set +
                  " --init " + model +
                  "/localize.json --passes 0 --pool-force --refine-force --rank-force --out " +
                  tuned + " --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  nlohmann::json t;
  std::ifstream(tuned) >> t;
  ASSERT_TRUE(t["_tuned_on"]["rescore"].is_object()) << t.dump();
  EXPECT_GT(t["_tuned_on"]["rescore"]["boxes"].get<int>(), 20);
  EXPECT_EQ(t["_tuned_on"]["images"].get<int>(), 20);
  const std::string dets2 = (tmp / "dets2.json").string(), eval2 = (tmp / "eval2.json").string();
  r = run_command(std::string(ANOMNOVIC_CLI_PATH) + " detect --mae " + model + " --localize " +
                  tuned + " --images " + set + "/images --out " + dets2 + " --threads 2");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  r = run_command(std::string(ANOMNOVIC_CLI_PATH) + " eval --gt " + set + "/gt.json --dets " +
                  dets2 + " --class-agnostic --json " + eval2);
  ASSERT_EQ(r.exit_code, 0) << r.output;
  nlohmann::json e2;
  std::ifstream(eval2) >> e2;
  std::printf(
      "refitted score on the same scenes (in-sample): AP %.4f AP50 %.4f, rescore %s, pool model "
      "%s\n",
      e2["stats"]["AP"].get<double>(), e2["stats"]["AP50"].get<double>(),
      t["_tuned_on"]["rescore"].dump().c_str(), t["_tuned_on"]["pool_model"].dump().c_str());
  // The variants and the pool model were fitted again (steps 4-5; --pool-force keeps the trees
  // that 20 scenes are too few to prefer), so the equality below covers the trees too: the
  // tuner's pool features and scores are the Localizer's.
  EXPECT_TRUE(t["pool_model"].is_object()) << t["_tuned_on"].dump();
  EXPECT_TRUE(t["_tuned_on"]["pool_model"]["kept"].get<bool>());
  // And the box refinement (step 6; --refine-force keeps its first stage): the Localizer moves the
  // boxes as the tuner's file says.
  ASSERT_TRUE(t["refine_model"].is_array()) << t["_tuned_on"].dump();
  EXPECT_GE(t["refine_model"].size(), 4u);
  EXPECT_EQ(t["refine_model"].size() % 4, 0u);
  // And the learned ranking (step 7; --rank-force keeps it): the Localizer ranks as the tuner did.
  EXPECT_TRUE(t["rank_model"].is_object()) << t["_tuned_on"].dump();
  EXPECT_TRUE(t["_tuned_on"]["rank_model"]["kept"].get<bool>());
  EXPECT_NEAR(e2["stats"]["AP"].get<double>(), t["_tuned_on"]["AP"].get<double>(), 1e-6);
  EXPECT_NEAR(e2["stats"]["AP50"].get<double>(), t["_tuned_on"]["AP50"].get<double>(), 1e-6);
  fs::remove_all(tmp);
}

}  // namespace
