// detect_command.hpp: `anomnovic detect --mae DIR (--image FILE | --images DIR) --out dets.json
// [--classifier DIR [--classes FILE] [--beam K] [--mode p|r|greedy]] [--viz DIR]
// [--max-detections N] [--isa --threads --cpus --placement]` (see docs/detect.md).
//
// Per image: read_rgb -> to_normalized_chw(image_size, config input_mean / input_std) ->
// MaeModel::run(1) -> Localizer::run(MAE output, MAE input, frame w, h) with the default
// LocalizeConfig (or --localize FILE / <mae>/localize.json) -> one COCO results entry per box:
// {"image_id", "bbox": [x, y, w, h] in the original image's pixels, "score", "category_id": 1,
// "noun": "object"} (what `anomnovic eval`'s load_coco_detections reads).
// With --classifier DIR (classifier.hpp; all boxes of an image are classified, in batches of the
// classifier's max_crops): "noun" is the best beam's noun, "class_prob" / "class_score" its
// probability / log-probability, "score" the AnomNOVIC detection score exp(0.14 * class_score)
// * anomaly score (detection_score), "anomaly_score" the box's score, and "category_id" is the
// 1-based index of the noun in the
// --classes list (prompted) or in the model's noun list (config.json vocab.nouns, prompt-free).
// A box for which no beam reached a guide target stays {"category_id": 1, "noun": "object"}.
//
// Image ids: --image FILE gets id 1; --images DIR takes every regular file of DIR whose name does
// not start with '.', sorted by name (byte order), ids 1..n over all of them (a file that fails to
// decode keeps its id, so the others' ids do not depend on it). Next to the output an images
// list is written, named by replacing a trailing ".json" of --out with ".images.json" (or
// appending ".images.json"): {"images": [{"id", "file_name", "width", "height"}], "failed":
// [{"id", "file_name", "error"}]} — its "images" array is the COCO GT "images" section, so a GT
// file can be matched by file name.
//
// --viz DIR: per decoded image, DIR/<stem>.png (DIR/<file name>.png if two files share a stem):
// the six panels of the paper's Fig. 2 in a 3 x 2 grid (see render_detect_viz).
//
// Exit codes: 0 ok; 1 a fatal input or output error (missing / wrong model directory, unreadable
// --image, --images DIR missing or without files, output not writable; nothing is written
// except, for an unwritable output, the viz files already made); 2 bad runtime options or
// arguments (--classes without --classifier, bad --mode / --beam); 3 with --images DIR, some images
// failed to decode: each is reported on `err` and listed in "failed", the others are processed
// and written, and the last line is "N images failed". Every file is written via a temporary
// name renamed into place, so no file is ever partially written.
#pragma once

#include <cstdio>
#include <string>
#include <vector>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

struct DetectCommandArgs {
  std::string mae_dir;
  std::string image;  // exactly one of image / images_dir
  std::string images_dir;
  std::string out;
  std::string viz_dir;         // empty: no visualisation
  float viz_min_score = 0.1f;  // boxes drawn in the viz's last panel (the JSON has them all)
  // Localization thresholds (localize_config.hpp); empty: <mae_dir>/localize.json if it exists,
  // else LocalizeConfig{}. A bad file is a fatal error (exit 1) naming the file and key.
  std::string localize_config;
  // MAE shift ensemble per axis (mae_shifts.hpp); 0: the localization config's mae_shifts.
  int mae_shifts = 0;
  float mae_zoom = 0.0f;  // MAE map zoom (mae_shifts.hpp); 0: the localization config's mae_zoom
  int max_detections = 100;
  std::string classifier;  // classifier model directory; empty: class-agnostic
  std::string classes;     // prompted class list (needs classifier)
  int beam = 10;
  std::string mode = "p";  // p, r or greedy
  RuntimeOptions rt;
};

// Returns the exit code (see the header comment); messages go to `err`.
int run_detect_command(const DetectCommandArgs& args, std::FILE* err);

// "x/dets.json" -> "x/dets.images.json"; "x/out" -> "x/out.images.json".
std::string detect_images_list_path(const std::string& out);

// Panel width of the visualisation; each panel is the frame scaled to this width (height
// round(kVizPanelWidth * H / W), at least 1) under a kVizTitleHeight title bar.
inline constexpr int kVizPanelWidth = 320;
inline constexpr int kVizTitleHeight = 24;

// The paper's Fig. 2 for one frame, after `loc.run(mae_out, mae_in, image.width, image.height,
// boxes)`: row 1: input | binary anomaly mask M_a (white; table mask M_t dark grey) | mask-based
// components' boxes on the input; row 2: reconstruction (MAE channels 0-2 de-normalised with
// mean / std) | S_r as a JET heat map with the reconstruction components' boxes | the final boxes
// with "<noun> 0.87" labels (labels[i], "object" where labels or labels[i] is null or empty;
// the number is the box's score); boxes scored below min_score are left out of that panel, whose
// title then counts them. Returns interleaved RGB of size
// (3 * kVizPanelWidth) x (2 * (panel height + kVizTitleHeight)). Offline code (allocates).
RgbImage render_detect_viz(const RgbImage& image, const float* mae_out,
                           const runtime::MaeConfig& config, const Localizer& loc, const Box* boxes,
                           int n_boxes, const char* const* labels = nullptr,
                           float min_score = 0.0f);

// Registers `anomnovic detect`; the callback sets *exit_code.
void add_detect_command(CLI::App* app, int* exit_code);

}  // namespace anomnovic::component
