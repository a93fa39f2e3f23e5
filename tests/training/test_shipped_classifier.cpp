// The shipped demo classifier (models/demo-classifier-s) through the runtime Classifier:
// classifier-eval's top-5 on fresh augmentations of the training-object images and on the
// held-out images must stay above floors set from MODEL_CARD.md's measurement (a broken or
// untrained model scores ~0: 390 names among 3118 guide nouns). Needs data/ (tools/fetch_data.sh).
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "anomnovic/training/classifier_train.hpp"
#include "run_command.hpp"

namespace anomnovic::training {
namespace {

namespace fs = std::filesystem;

TEST(ShippedClassifier, Top5AboveTheModelCardFloors) {
  if (!fs::exists(fs::path(ANOMNOVIC_DATA_DIR) / "objects" / "objects.json")) {
    GTEST_SKIP() << ANOMNOVIC_DATA_DIR << "/objects/objects.json missing: run tools/fetch_data.sh";
  }
  ClassifierEvalConfig c;
  c.model_dir = ANOMNOVIC_MODEL_DIR;
  c.data_dir = ANOMNOVIC_DATA_DIR;
  c.out_json =
      (fs::temp_directory_path() / ("anomnovic_shipped_cls_" + std::to_string(getpid()) + ".json"))
          .string();
  c.augment_per_image = 1;
  c.seed = 777;  // not the model card's seed: other augmentations than those measured there
  auto r = eval_classifier(c);
  ASSERT_TRUE(r) << r.error().message;
  std::ifstream in(c.out_json);
  const auto j = nlohmann::json::parse(in);
  fs::remove(c.out_json);
  const double seen5 = j["train_images_new_augmentations"]["top5"];
  const double held5 = j["heldout_images"]["top5"];
  std::printf("top-5: training objects (new augmentations) %.3f, held-out images %.3f\n", seen5,
              held5);
  EXPECT_EQ(j["heldout_images"]["images"], 59);
  EXPECT_GE(seen5, ANOMNOVIC_MIN_SEEN_TOP5);
  EXPECT_GE(held5, ANOMNOVIC_MIN_HELDOUT_TOP5);
}

// The model tokenizes class lists with its own learned merges file (config.json "tokenizer"):
// `infer decoder --classes` on the tower's embedding of an object image must take it (not the
// open_clip merges file, which this model does not ship) and answer with one of the classes, the
// same noun `infer classifier --classes` gives for the image.
TEST(ShippedClassifier, InferDecoderPromptedUsesTheModelsMergesFile) {
  const fs::path img = fs::path(ANOMNOVIC_DATA_DIR) / "objects" / "fluent" / "fluent-1f32e.png";
  if (!fs::exists(img)) GTEST_SKIP() << img << " missing: run tools/fetch_data.sh";
  const fs::path dir =
      fs::temp_directory_path() / ("anomnovic_shipped_cls_cli_" + std::to_string(getpid()));
  fs::create_directories(dir);
  std::ofstream(dir / "classes.txt") << "taco\nkey\ndrum\n";
  const std::string cli = ANOMNOVIC_CLI_PATH;
  const std::string model = ANOMNOVIC_MODEL_DIR;
  auto r =
      anomnovic::testing::run_command(cli + " infer tower --model " + model + "/tower --image " +
                                      img.string() + " --out " + (dir / "e.npy").string());
  ASSERT_EQ(r.exit_code, 0) << r.output;
  r = anomnovic::testing::run_command(cli + " infer decoder --model " + model + " --embeddings " +
                                      (dir / "e.npy").string() + " --classes " +
                                      (dir / "classes.txt").string() + " --json");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  const auto dec = nlohmann::json::parse(r.output.substr(r.output.find('[')));
  auto c = anomnovic::testing::run_command(cli + " infer classifier --model " + model +
                                           " --image " + img.string() + " --classes " +
                                           (dir / "classes.txt").string() + " --json");
  ASSERT_EQ(c.exit_code, 0) << c.output;
  const auto cls = nlohmann::json::parse(c.output.substr(c.output.find('{')));
  const std::string best = dec.at(0).at("results").at(0).at("noun");
  EXPECT_TRUE(best == "taco" || best == "key" || best == "drum") << dec.dump();
  EXPECT_EQ(best, cls.at("results").at(0).at("noun").get<std::string>()) << cls.dump();
  EXPECT_EQ(dec.at(0).at("results").at(0).at("score").get<double>(),
            cls.at("results").at(0).at("score").get<double>());
  fs::remove_all(dir);
}

}  // namespace
}  // namespace anomnovic::training
