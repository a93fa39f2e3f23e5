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

}  // namespace
}  // namespace anomnovic::training
