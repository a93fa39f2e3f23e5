// object_pool.hpp: the named RGBA object cut-outs that tools/fetch_data.sh extracts (Sweet Home 3D
// icons, Fluent 3D emoji), read from <data>/objects/objects.json:
//   {"version": 1, "objects": [{"id": "sh3d-cc0-0007", "name": "coffee mug",
//     "file": "sh3d/sh3d-cc0-0007.png", "source": "sweethome3d-furniture 1.8-1 BlendSwap-CC-0",
//     "license": "CC0-1.0", "split": "train" | "test" | "distractor"}, ...]}
// "file" is relative to <data>/objects/. The splits are disjoint (by id and by name): "train" is
// the pasting pool of the MAE, "test" the objects of the test scenes, "distractor" the known
// objects that belong to the `distractors` workspace variant.
#pragma once

#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::training {

struct Sprite {
  std::string id, name, source, license, split;
  cv::Mat rgba;  // CV_8UC4, channel order R, G, B, A (not OpenCV's BGR), tight to alpha > 0
};

// The sprites of one split ("train", "test", "distractor"; "" = all), in file order. Errors name
// the file and the entry: missing or malformed objects.json, a missing field, an unknown split,
// an unreadable image, an image without alpha, an empty alpha, duplicate ids.
runtime::Expected<std::vector<Sprite>> load_object_pool(const std::string& data_dir,
                                                        const std::string& split);

// Crops an RGBA image to the bounding box of alpha > 0 (a view into rgba; empty if alpha is 0
// everywhere).
cv::Mat crop_to_alpha(const cv::Mat& rgba);

}  // namespace anomnovic::training
