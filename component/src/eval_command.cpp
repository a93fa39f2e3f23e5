// eval_command.cpp: the `anomnovic eval` subcommand (COCO bbox AP), see eval_command.hpp.
#include "anomnovic/component/eval_command.hpp"

#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <system_error>

#include "anomnovic/component/cli.hpp"

namespace anomnovic::component {

using runtime::Result;
using runtime::Status;

namespace {

std::string tmp_name(const std::string& path, const std::string& ext) {
  return path + ".tmp" + std::to_string(static_cast<long>(getpid())) + ext;
}

Result rename_into_place(const std::string& tmp, const std::string& path) {
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);
  if (ec) {
    std::filesystem::remove(tmp, ec);
    return runtime::make_error(Status::kIoError, path + ": cannot write (rename failed)");
  }
  return {};
}

Result write_text_atomic(const std::string& path, const std::string& text) {
  const std::string tmp = tmp_name(path, "");
  {
    std::ofstream o(tmp, std::ios::binary | std::ios::trunc);
    if (!o) return runtime::make_error(Status::kIoError, path + ": cannot open for writing");
    o << text;
    o.flush();
    if (!o) {
      o.close();
      std::error_code ec;
      std::filesystem::remove(tmp, ec);
      return runtime::make_error(Status::kIoError, path + ": write error");
    }
  }
  return rename_into_place(tmp, path);
}

}  // namespace

Result write_pr_plot(const CocoEvalResult& r, const std::string& path) {
  const int W = 720, H = 540, left = 80, right = 30, top = 50, bottom = 70;
  const int pw = W - left - right, ph = H - top - bottom;
  cv::Mat img(H, W, CV_8UC3, cv::Scalar(255, 255, 255));
  const auto font = cv::FONT_HERSHEY_SIMPLEX;
  auto px = [&](double x, double y) {
    return cv::Point(left + static_cast<int>(std::lround(x * pw)),
                     top + ph - static_cast<int>(std::lround(y * ph)));
  };
  const cv::Scalar black(0, 0, 0), grid(225, 225, 225);
  for (int i = 0; i <= 10; ++i) {
    const double v = i / 10.0;
    cv::line(img, px(v, 0), px(v, 1), grid, 1);
    cv::line(img, px(0, v), px(1, v), grid, 1);
    cv::line(img, px(v, 0), px(v, 0) + cv::Point(0, 6), black, 1);
    cv::line(img, px(0, v), px(0, v) - cv::Point(6, 0), black, 1);
    if (i % 2 == 0) {
      char buf[8];
      std::snprintf(buf, sizeof(buf), "%.1f", v);
      cv::putText(img, buf, px(v, 0) + cv::Point(-14, 24), font, 0.45, black, 1, cv::LINE_AA);
      cv::putText(img, buf, px(0, v) + cv::Point(-42, 5), font, 0.45, black, 1, cv::LINE_AA);
    }
  }
  cv::rectangle(img, px(0, 1), px(1, 0), black, 1);
  cv::putText(img, "recall", cv::Point(left + pw / 2 - 25, H - 20), font, 0.6, black, 1,
              cv::LINE_AA);
  // Vertical axis label: draw horizontally, then rotate into place.
  {
    cv::Mat label(30, 120, CV_8UC3, cv::Scalar(255, 255, 255));
    cv::putText(label, "precision", cv::Point(5, 21), font, 0.6, black, 1, cv::LINE_AA);
    cv::Mat rot;
    cv::rotate(label, rot, cv::ROTATE_90_COUNTERCLOCKWISE);
    rot.copyTo(img(cv::Rect(2, top + ph / 2 - 60, rot.cols, rot.rows)));
  }
  char title[128];
  std::snprintf(title, sizeof(title), "Precision-recall (area all, maxDets 100)  AP=%.3f",
                r.stats[0]);
  cv::putText(img, title, cv::Point(left, 30), font, 0.6, black, 1, cv::LINE_AA);

  struct Curve {
    int t;
    double thr;
    cv::Scalar color;
    int width;  // the first curve wider, so that coinciding curves both show
  };
  const Curve curves[2] = {{0, 0.50, cv::Scalar(200, 90, 20), 4},
                           {5, 0.75, cv::Scalar(30, 30, 220), 2}};
  int legend_row = 0;
  for (const Curve& c : curves) {
    const auto p = r.mean_precision_curve(c.t);
    const bool valid = p[0] > -1;
    if (valid) {
      std::vector<cv::Point> pts;
      for (int k = 0; k < kCocoNumRecall; ++k) pts.push_back(px(r.rec_thrs[k], p[k]));
      cv::polylines(img, pts, false, c.color, c.width, cv::LINE_AA);
    }
    double ap = -1;
    if (valid) {
      double s = 0;
      for (double v : p) s += v;
      ap = s / kCocoNumRecall;
    }
    char buf[64];
    std::snprintf(buf, sizeof(buf), valid ? "IoU=%.2f  AP=%.3f" : "IoU=%.2f  (no GT)", c.thr, ap);
    const cv::Point o(left + pw - 210, top + 25 + 24 * legend_row++);
    cv::line(img, o + cv::Point(0, -5), o + cv::Point(30, -5), c.color, c.width, cv::LINE_AA);
    cv::putText(img, buf, o + cv::Point(38, 0), font, 0.5, black, 1, cv::LINE_AA);
  }
  const std::string tmp = tmp_name(path, ".png");
  bool ok = false;
  try {
    ok = cv::imwrite(tmp, img);
  } catch (const cv::Exception&) {
    ok = false;
  }
  if (!ok) {
    std::error_code ec;
    std::filesystem::remove(tmp, ec);
    return runtime::make_error(Status::kIoError, path + ": cannot write PNG");
  }
  return rename_into_place(tmp, path);
}

int run_eval_command(const EvalCommandArgs& a, std::FILE* out, std::FILE* err) {
  auto gt = load_coco_gt(a.gt);
  if (!gt) {
    std::fprintf(err, "anomnovic eval: %s\n", gt.error().message.c_str());
    return 1;
  }
  auto dets = load_coco_detections(a.dets, *gt);
  if (!dets) {
    std::fprintf(err, "anomnovic eval: %s\n", dets.error().message.c_str());
    return 1;
  }
  // Category-aware: a detection's noun beats its id (see by_id). Class-agnostic: categories do
  // not matter, so ids are kept and the noun matching below only reports.
  if (!a.by_id && !a.class_agnostic) {
    for (CocoDetection& d : *dets) {
      if (!d.noun.empty()) d.category_id.reset();
    }
  }
  // Loaded in place (no move of the lemma table).
  std::optional<runtime::Expected<SynonymSets>> syn;
  if (!a.wordnet.empty()) {
    syn.emplace(SynonymSets::load_wordnet_data(a.wordnet));
    if (!*syn) {
      std::fprintf(err, "anomnovic eval: --wordnet %s\n", syn->error().message.c_str());
      return 1;
    }
  }
  const NounMatchStats nm = resolve_detection_nouns(*gt, syn ? &**syn : nullptr, &*dets);
  if (nm.exact + nm.synonym + nm.unmatched > 0) {
    std::fprintf(
        err,
        "anomnovic eval: nouns mapped to GT categories: %zu exact, %zu synonym, "
        "%zu unmatched (%s)\n",
        nm.exact, nm.synonym, nm.unmatched,
        a.class_agnostic ? "class-agnostic: every detection is evaluated" : "not evaluated");
  }
  std::optional<CciResult> cci;
  if (a.cci) cci = evaluate_cci(*gt, *dets, syn ? &**syn : nullptr);
  if (a.class_agnostic && !gt->categories.empty()) {
    // Every detection takes part whatever its label (an unmatched noun without an id included).
    for (CocoDetection& d : *dets) {
      if (!d.category_id) d.category_id = gt->categories.front().id;
    }
  }
  CocoEvalParams params;
  params.use_cats = !a.class_agnostic;
  const CocoEvalResult r = evaluate_coco(*gt, *dets, params);

  if (!a.plots_dir.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(a.plots_dir, ec);
    if (ec) {
      std::fprintf(err, "anomnovic eval: --plots %s: cannot create directory: %s\n",
                   a.plots_dir.c_str(), ec.message().c_str());
      return 1;
    }
    if (Result w = write_pr_plot(r, a.plots_dir + "/pr_curves.png"); !w) {
      std::fprintf(err, "anomnovic eval: %s\n", w.error().message.c_str());
      return 1;
    }
  }
  if (!a.json_out.empty()) {
    nlohmann::json j;
    j["class_agnostic"] = a.class_agnostic;
    for (int i = 0; i < 12; ++i) j["stats"][kCocoStatNames[i]] = r.stats[i];
    j["per_category"] = nlohmann::json::array();
    if (r.use_cats) {
      for (std::size_t k = 0; k < r.cat_ids.size(); ++k) {
        std::string name;
        for (const CocoCategory& c : gt->categories) {
          if (c.id == r.cat_ids[k]) name = c.name;
        }
        j["per_category"].push_back(
            {{"id", r.cat_ids[k]}, {"name", name}, {"AP", r.per_category_ap[k]}});
      }
    }
    j["noun_matching"] = {
        {"exact", nm.exact}, {"synonym", nm.synonym}, {"unmatched", nm.unmatched}};
    if (cci) {
      j["cci"] = {{"objects", cci->objects},
                  {"correct", cci->correct},
                  {"close", cci->close},
                  {"incorrect", cci->incorrect},
                  {"missed", cci->missed},
                  {"unlabeled", cci->unlabeled},
                  {"accuracy", cci->accuracy},
                  {"accuracy_detected", cci->accuracy_detected},
                  {"closeness", syn ? "wordnet" : "exact names only"}};
    }
    if (Result w = write_text_atomic(a.json_out, j.dump(2) + "\n"); !w) {
      std::fprintf(err, "anomnovic eval: %s\n", w.error().message.c_str());
      return 1;
    }
  }
  std::fputs(format_coco_summary(r).c_str(), out);
  if (cci) {
    std::fprintf(out,
                 " Correct/close/incorrect (automatic, WordNet%s; best detection with IoU >= 0.5 "
                 "per object):\n  objects %zu: correct %zu, close %zu, incorrect %zu (unlabeled "
                 "%zu), missed %zu; accuracy %.3f, on detected objects %.3f\n",
                 syn ? "" : " not given: exact names only", cci->objects, cci->correct, cci->close,
                 cci->incorrect, cci->unlabeled, cci->missed, cci->accuracy,
                 cci->accuracy_detected);
  }
  return 0;
}

void add_eval_command(CLI::App* app, int* exit_code) {
  auto args = std::make_shared<EvalCommandArgs>();
  CLI::App* cmd = app->add_subcommand("eval", "COCO bbox AP of detections (pycocotools semantics)");
  cmd->add_option("--gt", args->gt, "Ground truth, COCO JSON")->required();
  cmd->add_option("--dets", args->dets, "Detections, COCO results JSON array")->required();
  cmd->add_flag("--class-agnostic", args->class_agnostic, "Pool all categories (useCats=0)");
  cmd->add_flag("--cci", args->cci,
                "Also NOVIC-style correct/close/incorrect noun accuracy of the best detection "
                "(IoU >= 0.5) per GT object; closeness from --wordnet (same synset: correct, "
                "direct hypernym/hyponym: close), an automatic stand-in for manual annotation");
  cmd->add_option("--wordnet", args->wordnet,
                  "WordNet data.noun for synonym noun matching (e.g. "
                  "/usr/share/wordnet/data.noun from wordnet-base)");
  cmd->add_flag("--by-id", args->by_id,
                "Take the category_id of detections that also carry a noun (default: a noun is "
                "matched to the GT names and its category_id ignored, since `detect "
                "--classifier` ids index the model's noun list or the --classes file, not the GT)");
  cmd->add_option("--json", args->json_out, "Write the stats and per-category AP as JSON");
  cmd->add_option("--plots", args->plots_dir, "Write precision-recall plots (PNG) to DIR");
  cmd->callback([args, exit_code]() { *exit_code = run_eval_command(*args, stdout, stderr); });
}

}  // namespace anomnovic::component
