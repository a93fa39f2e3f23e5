// eval_command.hpp: `anomnovic eval --gt gt.json --dets dets.json [--class-agnostic]
// [--wordnet data.noun] [--json out.json] [--plots DIR]`.
//
// Prints the 12 COCOeval.summarize() lines to `out`. Detections that carry a noun instead of a
// GT category are mapped by exact name, then (with --wordnet) by WordNet synonym; the counts go
// to `err`. --json writes {"stats": {"AP": ..}, "per_category": [{"id", "name", "AP"}],
// "class_agnostic", "noun_matching": {...}} via a temporary file renamed into place. --plots
// writes DIR/pr_curves.png (precision-recall at IoU 0.50 and 0.75, mean over categories).
// Any error: a message naming the file and field on `err`, exit code 1, and no output written
// (outputs are produced only after the evaluation succeeded, each through tmp + rename).
#pragma once

#include <cstdio>
#include <string>

#include "anomnovic/component/coco_eval.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

struct EvalCommandArgs {
  std::string gt;
  std::string dets;
  bool class_agnostic = false;
  std::string wordnet;  // empty: exact-name noun matching only
  bool cci = false;     // also correct/close/incorrect noun accuracy (evaluate_cci)
  // Keep the category_id of detections that also carry a noun. Default (false): such a
  // detection is mapped by its noun, because `anomnovic detect --classifier` ids index the
  // model's noun list (prompt-free) or the --classes file (prompted), not the GT categories.
  bool by_id = false;
  std::string json_out;
  std::string plots_dir;
};

// Returns the exit code: 0 ok, 1 input or output error.
int run_eval_command(const EvalCommandArgs& args, std::FILE* out, std::FILE* err);

// Draws the PR curves (IoU 0.50 and 0.75) of `r` as a PNG at `path` (tmp + rename).
runtime::Result write_pr_plot(const CocoEvalResult& r, const std::string& path);

}  // namespace anomnovic::component
