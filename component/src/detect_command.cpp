// detect_command.cpp: `anomnovic detect` (MAE -> Localizer -> COCO results JSON, Fig. 2
// visualisation), see detect_command.hpp.
#include "anomnovic/component/detect_command.hpp"

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <set>
#include <system_error>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/component/coco_eval.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/component/mae_shifts.hpp"

namespace anomnovic::component {

using runtime::Result;
using runtime::Status;

namespace {

namespace fs = std::filesystem;

std::string tmp_name(const std::string& path, const std::string& ext) {
  return path + ".tmp" + std::to_string(static_cast<long>(getpid())) + ext;
}

// Writes `text` to a temporary file beside `path` (not yet renamed); returns its name.
runtime::Expected<std::string> write_tmp(const std::string& path, const std::string& text) {
  const std::string tmp = tmp_name(path, "");
  std::ofstream o(tmp, std::ios::binary | std::ios::trunc);
  if (!o) return runtime::make_error(Status::kIoError, path + ": cannot open for writing");
  o << text;
  o.flush();
  if (!o) {
    o.close();
    std::error_code ec;
    fs::remove(tmp, ec);
    return runtime::make_error(Status::kIoError, path + ": write error");
  }
  return tmp;
}

Result rename_into_place(const std::string& tmp, const std::string& path) {
  std::error_code ec;
  fs::rename(tmp, path, ec);
  if (ec) {
    fs::remove(tmp, ec);
    return runtime::make_error(Status::kIoError, path + ": cannot write (rename failed)");
  }
  return {};
}

Result write_png_atomic(const cv::Mat& bgr, const std::string& path) {
  const std::string tmp = tmp_name(path, ".png");
  bool ok = false;
  try {
    ok = cv::imwrite(tmp, bgr);
  } catch (const cv::Exception&) {
    ok = false;
  }
  if (!ok) {
    std::error_code ec;
    fs::remove(tmp, ec);
    return runtime::make_error(Status::kIoError, path + ": cannot write PNG");
  }
  return rename_into_place(tmp, path);
}

cv::Mat to_bgr_mat(const RgbImage& image) {
  cv::Mat rgb(image.height, image.width, CV_8UC3, const_cast<std::uint8_t*>(image.pixels.data()));
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  return bgr;
}

// One panel: `content` (BGR, panel size) under a title bar.
void place_panel(cv::Mat* canvas, int col, int row, int pw, int ph, const cv::Mat& content,
                 const std::string& title) {
  const int x0 = col * pw;
  const int y0 = row * (ph + kVizTitleHeight);
  cv::rectangle(*canvas, cv::Rect(x0, y0, pw, kVizTitleHeight), cv::Scalar(40, 40, 40), cv::FILLED);
  cv::putText(*canvas, title, cv::Point(x0 + 6, y0 + kVizTitleHeight - 7), cv::FONT_HERSHEY_SIMPLEX,
              0.45, cv::Scalar(255, 255, 255), 1, cv::LINE_AA);
  content.copyTo((*canvas)(cv::Rect(x0, y0 + kVizTitleHeight, pw, ph)));
}

// A map-pixel box [x0, x1) x [y0, y1) of an S x S map as a panel rectangle.
cv::Rect map_box_to_panel(const Component& c, int s, int pw, int ph) {
  const int x0 = static_cast<int>(std::floor(static_cast<double>(c.x0) * pw / s));
  const int y0 = static_cast<int>(std::floor(static_cast<double>(c.y0) * ph / s));
  const int x1 = static_cast<int>(std::ceil(static_cast<double>(c.x1) * pw / s));
  const int y1 = static_cast<int>(std::ceil(static_cast<double>(c.y1) * ph / s));
  return cv::Rect(x0, y0, std::max(1, x1 - x0), std::max(1, y1 - y0));
}

cv::Mat map_to_panel(const cv::Mat& map, int pw, int ph) {
  cv::Mat out;
  cv::resize(map, out, cv::Size(pw, ph), 0, 0, cv::INTER_NEAREST);
  return out;
}

std::string score_label(const char* noun, float score) {
  char buf[kNounBytes + 32];
  std::snprintf(buf, sizeof(buf), "%s %.2f", noun, static_cast<double>(score));
  return buf;
}

}  // namespace

std::string detect_images_list_path(const std::string& out) {
  const std::string ext = ".json";
  if (out.size() > ext.size() && out.compare(out.size() - ext.size(), ext.size(), ext) == 0) {
    return out.substr(0, out.size() - ext.size()) + ".images.json";
  }
  return out + ".images.json";
}

RgbImage render_detect_viz(const RgbImage& image, const float* mae_out,
                           const runtime::MaeConfig& config, const Localizer& loc, const Box* boxes,
                           int n_boxes, const char* const* labels, float min_score) {
  const int s = loc.map_size();
  const int pw = kVizPanelWidth;
  const int ph = std::max(
      1, static_cast<int>(std::lround(static_cast<double>(pw) * image.height / image.width)));
  cv::Mat canvas(2 * (ph + kVizTitleHeight), 3 * pw, CV_8UC3, cv::Scalar(0, 0, 0));

  cv::Mat input;
  cv::resize(to_bgr_mat(image), input, cv::Size(pw, ph), 0, 0, cv::INTER_AREA);
  place_panel(&canvas, 0, 0, pw, ph, input, "input");

  // Binary anomaly mask, with the table mask for context.
  cv::Mat mask(s, s, CV_8UC1);
  const auto table = loc.table_mask();
  const auto anom = loc.anomaly_mask();
  for (int i = 0; i < s * s; ++i) {
    mask.data[i] =
        anom[static_cast<std::size_t>(i)] ? 255 : (table[static_cast<std::size_t>(i)] ? 64 : 0);
  }
  cv::Mat mask_bgr;
  cv::cvtColor(map_to_panel(mask, pw, ph), mask_bgr, cv::COLOR_GRAY2BGR);
  place_panel(&canvas, 1, 0, pw, ph, mask_bgr, "anomaly mask (grey: table)");

  cv::Mat mask_boxes = input.clone();
  for (const Component& c : loc.mask_components()) {
    cv::rectangle(mask_boxes, map_box_to_panel(c, s, pw, ph), cv::Scalar(0, 0, 255), 2);
  }
  place_panel(&canvas, 2, 0, pw, ph, mask_boxes, "mask-based anomalies");

  // Reconstruction: channels 0-2 de-normalised.
  cv::Mat recon(s, s, CV_8UC3);
  const std::size_t plane = static_cast<std::size_t>(s) * s;
  for (int y = 0; y < s; ++y) {
    for (int x = 0; x < s; ++x) {
      const std::size_t i = static_cast<std::size_t>(y) * s + x;
      cv::Vec3b& px = recon.at<cv::Vec3b>(y, x);
      for (int c = 0; c < 3; ++c) {
        const float v =
            (mae_out[c * plane + i] * config.input_std[c] + config.input_mean[c]) * 255.0f;
        px[2 - c] = static_cast<std::uint8_t>(std::clamp(std::lround(v), 0L, 255L));
      }
    }
  }
  cv::Mat recon_panel;
  cv::resize(recon, recon_panel, cv::Size(pw, ph), 0, 0, cv::INTER_LINEAR);
  place_panel(&canvas, 0, 1, pw, ph, recon_panel, "reconstruction");

  // S_r heat map (0 -> blue, 1 -> red) with the reconstruction-based components.
  cv::Mat sr(s, s, CV_8UC1);
  const auto score = loc.recon_score();
  for (std::size_t i = 0; i < plane; ++i) {
    sr.data[i] = static_cast<std::uint8_t>(std::clamp(std::lround(score[i] * 255.0f), 0L, 255L));
  }
  cv::Mat heat;
  cv::applyColorMap(map_to_panel(sr, pw, ph), heat, cv::COLORMAP_JET);
  for (const Component& c : loc.recon_components()) {
    cv::rectangle(heat, map_box_to_panel(c, s, pw, ph), cv::Scalar(255, 255, 255), 1);
  }
  place_panel(&canvas, 1, 1, pw, ph, heat, "S_r (reconstruction score)");

  // Final boxes with labels, frame pixels -> panel pixels.
  cv::Mat merged = input.clone();
  const double fx = static_cast<double>(pw) / image.width;
  const double fy = static_cast<double>(ph) / image.height;
  int drawn = 0;
  for (int i = 0; i < n_boxes; ++i) {
    const Box& b = boxes[i];
    if (b.score < min_score) continue;
    ++drawn;
    const cv::Scalar color = b.source == BoxSource::kMerged ? cv::Scalar(0, 255, 0)
                             : b.source == BoxSource::kMask ? cv::Scalar(0, 0, 255)
                                                            : cv::Scalar(255, 128, 0);
    const cv::Point p0(static_cast<int>(std::floor(b.x * fx)),
                       static_cast<int>(std::floor(b.y * fy)));
    const cv::Point p1(static_cast<int>(std::ceil((b.x + b.w) * fx)) - 1,
                       static_cast<int>(std::ceil((b.y + b.h) * fy)) - 1);
    cv::rectangle(merged, p0, p1, color, 2);
    const char* noun =
        labels != nullptr && labels[i] != nullptr && labels[i][0] != '\0' ? labels[i] : "object";
    const std::string label = score_label(noun, b.score);
    int baseline = 0;
    const cv::Size ts = cv::getTextSize(label, cv::FONT_HERSHEY_SIMPLEX, 0.4, 1, &baseline);
    const int ty = std::max(p0.y, ts.height + 4);
    cv::rectangle(merged, cv::Rect(p0.x, ty - ts.height - 4, ts.width + 4, ts.height + 4), color,
                  cv::FILLED);
    cv::putText(merged, label, cv::Point(p0.x + 2, ty - 3), cv::FONT_HERSHEY_SIMPLEX, 0.4,
                cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  }
  std::string title = "merged boxes";
  if (drawn < n_boxes) {
    char buf[96];
    std::snprintf(buf, sizeof(buf), "merged boxes (%d of %d: score >= %.2f)", drawn, n_boxes,
                  static_cast<double>(min_score));
    title = buf;
  }
  place_panel(&canvas, 2, 1, pw, ph, merged, title.c_str());

  cv::Mat rgb;
  cv::cvtColor(canvas, rgb, cv::COLOR_BGR2RGB);
  RgbImage out;
  out.width = rgb.cols;
  out.height = rgb.rows;
  out.pixels.assign(rgb.data, rgb.data + static_cast<std::size_t>(rgb.cols) * rgb.rows * 3);
  return out;
}

int run_detect_command(const DetectCommandArgs& a, std::FILE* err) {
  const char* tag = "anomnovic detect";
  if (!a.classes.empty() && a.classifier.empty()) {
    std::fprintf(err, "%s: --classes needs --classifier DIR\n", tag);
    return 2;
  }
  ClassifierMode mode = ClassifierMode::kPlain;
  if (!parse_classifier_mode(a.mode, &mode)) {
    std::fprintf(err, "%s: --mode: expected p, r or greedy, got '%s'\n", tag, a.mode.c_str());
    return 2;
  }
  if (a.beam < 1) {
    std::fprintf(err, "%s: --beam: expected >= 1, got %d\n", tag, a.beam);
    return 2;
  }
  if (a.image.empty() == a.images_dir.empty()) {
    std::fprintf(err, "%s: give exactly one of --image FILE and --images DIR\n", tag);
    return 2;
  }
  if (a.max_detections < 1) {
    std::fprintf(err, "%s: --max-detections: expected >= 1, got %d\n", tag, a.max_detections);
    return 2;
  }
  auto rt = resolve_runtime(a.rt);
  if (!rt) {
    std::fprintf(err, "%s: %s\n", tag, rt.error().message.c_str());
    return 2;
  }
  auto lc = a.localize_config.empty() ? model_localize_config(a.mae_dir)
                                      : load_localize_config(a.localize_config);
  if (!lc) {
    std::fprintf(err, "%s: localization thresholds: %s\n", tag, lc.error().message.c_str());
    return 1;
  }
  if (a.mae_shifts != 0) lc->mae_shifts = a.mae_shifts;
  if (a.mae_zoom != 0.0f) lc->mae_zoom = a.mae_zoom;
  runtime::MaeOptions mo;
  mo.isa = rt->isa;
  mo.placement = rt->placement;
  auto model = load_mae_with_shifts(a.mae_dir, *rt->pool, mo, lc->mae_shifts, lc->mae_zoom);
  if (!model) {
    std::fprintf(err, "%s: --mae %s: %s\n", tag, a.mae_dir.c_str(), model.error().message.c_str());
    return 1;
  }
  MaeShifts& shifts = model->shifts;
  runtime::MaeModel& mae = *model->model;
  const runtime::MaeConfig& cfg = mae.config();
  if (cfg.in_channels != 3 || cfg.out_channels != 5) {
    std::fprintf(err,
                 "%s: %s/config.json: expected in_channels 3 and out_channels 5 (RGB, table, "
                 "anomaly), got %d and %d\n",
                 tag, a.mae_dir.c_str(), cfg.in_channels, cfg.out_channels);
    return 1;
  }
  const int map = shifts.map_size();
  auto loc = Localizer::configure(*lc, map, a.max_detections);
  if (!loc) {
    std::fprintf(err, "%s: %s\n", tag, loc.error().message.c_str());
    return 1;
  }
  std::vector<float> map_in(static_cast<std::size_t>(3) * map * map);

  // Inputs: (path, file name).
  std::vector<std::pair<std::string, std::string>> files;
  if (!a.image.empty()) {
    files.emplace_back(a.image, fs::path(a.image).filename().string());
  } else {
    std::error_code ec;
    if (!fs::is_directory(a.images_dir, ec)) {
      std::fprintf(err, "%s: --images %s: not a directory\n", tag, a.images_dir.c_str());
      return 1;
    }
    for (const auto& e : fs::directory_iterator(a.images_dir, ec)) {
      const std::string name = e.path().filename().string();
      if (name.empty() || name[0] == '.') continue;
      std::error_code ec2;
      if (!e.is_regular_file(ec2)) continue;
      files.emplace_back(e.path().string(), name);
    }
    if (ec) {
      std::fprintf(err, "%s: --images %s: cannot list: %s\n", tag, a.images_dir.c_str(),
                   ec.message().c_str());
      return 1;
    }
    if (files.empty()) {
      std::fprintf(err, "%s: --images %s: no files\n", tag, a.images_dir.c_str());
      return 1;
    }
    std::sort(files.begin(), files.end(),
              [](const auto& x, const auto& y) { return x.second < y.second; });
  }
  if (!a.viz_dir.empty()) {
    std::error_code ec;
    fs::create_directories(a.viz_dir, ec);
    if (ec || !fs::is_directory(a.viz_dir, ec)) {
      std::fprintf(err, "%s: --viz %s: cannot create directory\n", tag, a.viz_dir.c_str());
      return 1;
    }
  }

  // The classifier, (re)configured for the largest frame seen so far (offline: allocation is
  // fine here, classify() itself does not allocate).
  ClassifierOptions co;
  co.beam = a.beam;
  co.mode = mode;
  co.pool = rt->pool.get();
  co.isa = rt->isa;
  co.placement = rt->placement;
  co.max_crops = 8;
  if (!a.classes.empty()) {
    auto list = load_class_list(a.classes);
    if (!list) {
      std::fprintf(err, "%s: --classes %s\n", tag, list.error().message.c_str());
      return 1;
    }
    co.classes = std::move(*list);
  }
  std::unique_ptr<Classifier> classifier;
  auto ensure_classifier = [&](int w, int h) -> bool {
    if (classifier && w <= co.max_frame_width && h <= co.max_frame_height) return true;
    co.max_frame_width = std::max(w, classifier ? co.max_frame_width : 1920);
    co.max_frame_height = std::max(h, classifier ? co.max_frame_height : 1440);
    classifier.reset();
    auto c = Classifier::configure(a.classifier, co);
    if (!c) {
      std::fprintf(err, "%s: --classifier %s\n", tag, c.error().message.c_str());
      return false;
    }
    classifier = std::move(*c);
    return true;
  };
  if (!a.classifier.empty() && !ensure_classifier(1, 1)) return 1;
  std::vector<CropClass> classes(static_cast<std::size_t>(a.max_detections));
  std::vector<const char*> labels(static_cast<std::size_t>(a.max_detections), nullptr);

  nlohmann::json dets = nlohmann::json::array();
  std::size_t n_dets = 0;
  nlohmann::json images = nlohmann::json::array();
  nlohmann::json failed = nlohmann::json::array();
  std::vector<Box> boxes(static_cast<std::size_t>(a.max_detections));
  std::set<std::string> viz_names;
  for (std::size_t k = 0; k < files.size(); ++k) {
    const std::int64_t id = static_cast<std::int64_t>(k) + 1;
    const auto& [path, name] = files[k];
    auto image = read_rgb(path);
    if (!image) {
      if (!a.image.empty()) {
        std::fprintf(err, "%s: %s\n", tag, image.error().message.c_str());
        return 1;
      }
      std::fprintf(err, "%s: skipping %s\n", tag, image.error().message.c_str());
      failed.push_back({{"id", id}, {"file_name", name}, {"error", image.error().message}});
      continue;
    }
    to_normalized_chw(*image, map, cfg.input_mean, cfg.input_std, map_in.data());
    shifts.run(mae, map_in.data());
    const int n =
        loc->run(shifts.output(), map_in.data(), image->width, image->height, boxes.data());
    images.push_back(
        {{"id", id}, {"file_name", name}, {"width", image->width}, {"height", image->height}});
    if (classifier && n > 0) {
      if (!ensure_classifier(image->width, image->height)) return 1;
      const ImageView view{image->width, image->height, PixelFormat::kRgb8,
                           static_cast<std::size_t>(image->width) * 3, image->pixels.data()};
      for (int off = 0; off < n; off += classifier->max_crops()) {
        const int m = std::min(classifier->max_crops(), n - off);
        if (classifier->classify(view, boxes.data() + off, m, classes.data() + off) != m) {
          std::fprintf(err, "%s: %s: classifier failed\n", tag, path.c_str());
          return 1;
        }
      }
    }
    for (int i = 0; i < n; ++i) {
      const Box& b = boxes[static_cast<std::size_t>(i)];
      nlohmann::json d{{"image_id", id},
                       {"bbox",
                        {static_cast<double>(b.x), static_cast<double>(b.y),
                         static_cast<double>(b.w), static_cast<double>(b.h)}},
                       {"score", static_cast<double>(b.score)}};
      labels[static_cast<std::size_t>(i)] = nullptr;
      const CropClass* c = classifier ? &classes[static_cast<std::size_t>(i)] : nullptr;
      if (c != nullptr && c->count > 0) {
        const NounResult& best = c->best();
        d["category_id"] = best.index + 1;
        d["noun"] = best.noun;
        d["class_prob"] = static_cast<double>(best.prob);
        d["class_score"] = static_cast<double>(best.score);
        // AnomNOVIC's detection score; the box's own score is kept as anomaly_score.
        d["anomaly_score"] = static_cast<double>(b.score);
        d["score"] = static_cast<double>(detection_score(best.score, b.score));
        labels[static_cast<std::size_t>(i)] = best.noun;
      } else {
        // Class-agnostic (no classifier), or no beam reached a guide target.
        d["category_id"] = 1;
        d["noun"] = "object";
      }
      dets.push_back(std::move(d));
      ++n_dets;
    }
    if (!a.viz_dir.empty()) {
      std::string viz_name = fs::path(name).stem().string() + ".png";
      if (!viz_names.insert(viz_name).second) {
        viz_name = name + ".png";
        viz_names.insert(viz_name);
      }
      const RgbImage viz = render_detect_viz(*image, shifts.output(), cfg, *loc, boxes.data(), n,
                                             labels.data(), a.viz_min_score);
      cv::Mat rgb(viz.height, viz.width, CV_8UC3, const_cast<std::uint8_t*>(viz.pixels.data()));
      cv::Mat bgr;
      cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
      if (auto r = write_png_atomic(bgr, (fs::path(a.viz_dir) / viz_name).string()); !r) {
        std::fprintf(err, "%s: %s\n", tag, r.error().message.c_str());
        return 1;
      }
    }
  }

  // Both outputs go to temporary files first; renamed only when both are complete.
  const std::string list_path = detect_images_list_path(a.out);
  const nlohmann::json list{{"images", images}, {"failed", failed}};
  auto tmp_dets = write_tmp(a.out, dets.dump() + "\n");
  if (!tmp_dets) {
    std::fprintf(err, "%s: %s\n", tag, tmp_dets.error().message.c_str());
    return 1;
  }
  auto tmp_list = write_tmp(list_path, list.dump(1) + "\n");
  if (!tmp_list) {
    std::error_code ec;
    fs::remove(*tmp_dets, ec);
    std::fprintf(err, "%s: %s\n", tag, tmp_list.error().message.c_str());
    return 1;
  }
  if (auto r = rename_into_place(*tmp_list, list_path); !r) {
    std::error_code ec;
    fs::remove(*tmp_dets, ec);
    std::fprintf(err, "%s: %s\n", tag, r.error().message.c_str());
    return 1;
  }
  if (auto r = rename_into_place(*tmp_dets, a.out); !r) {
    std::fprintf(err, "%s: %s\n", tag, r.error().message.c_str());
    return 1;
  }
  std::fprintf(err, "%s: %zu detections in %zu images -> %s (images list %s; isa %s, %d threads)\n",
               tag, n_dets, images.size(), a.out.c_str(), list_path.c_str(),
               kernels::to_string(rt->isa), rt->pool->size());
  if (!failed.empty()) {
    std::fprintf(err, "%zu images failed\n", failed.size());
    return 3;
  }
  return 0;
}

void add_detect_command(CLI::App* app, int* exit_code) {
  auto args = std::make_shared<DetectCommandArgs>();
  CLI::App* cmd = app->add_subcommand(
      "detect",
      "MAE anomaly detector: images -> boxes (class-agnostic, or nouns with --classifier), COCO "
      "results JSON");
  cmd->add_option("--mae", args->mae_dir, "MAE model directory (config.json + model.safetensors)")
      ->required();
  auto* image = cmd->add_option("--image", args->image, "One input image");
  auto* images = cmd->add_option("--images", args->images_dir,
                                 "Directory of images (all non-hidden files, sorted by name)");
  image->excludes(images);
  cmd->add_option("--out", args->out, "Output COCO results JSON (plus <out>.images.json)")
      ->required();
  cmd->add_option("--viz", args->viz_dir, "Write a Fig. 2 style PNG per image to DIR");
  cmd->add_option("--viz-min-score", args->viz_min_score,
                  "Draw only the boxes scored at least this in the last --viz panel (the JSON "
                  "has every box)")
      ->capture_default_str()
      ->check(CLI::Range(0.0f, 1.0f));
  cmd->add_option("--localize", args->localize_config,
                  "Localization thresholds (JSON, docs/localization.md; default: the MAE "
                  "directory's localize.json if present, else the built-in defaults)");
  cmd->add_option("--mae-shifts", args->mae_shifts,
                  "MAE shift ensemble per axis: k^2 copies shifted by patch/k, averaged (default: "
                  "the localization config's mae_shifts; 1 = off)")
      ->check(CLI::Range(1, 16));
  cmd->add_option("--mae-zoom", args->mae_zoom,
                  "MAE map zoom: the frame squash-resized to round(S * zoom)^2 and covered by "
                  "overlapping MAE windows (default: the localization config's mae_zoom; 1 = off)")
      ->check(CLI::Range(1.0, 4.0));
  cmd->add_option("--max-detections", args->max_detections, "Boxes per image (default 100)")
      ->check(CLI::Range(1, 100000));
  cmd->add_option("--classifier", args->classifier,
                  "NOVIC classifier model directory (decoder + tower/, docs/novic.md): a noun per "
                  "box");
  cmd->add_option("--classes", args->classes,
                  "Prompted mode: class names, one per line (category_id = 1-based line index "
                  "among the names); needs --classifier");
  cmd->add_option("--beam", args->beam, "Classifier beam width K (default 10)");
  cmd->add_option("--mode", args->mode, "Classifier guide mode: p (default), r or greedy");
  add_runtime_options(cmd, &args->rt);
  cmd->callback([args, exit_code] { *exit_code = run_detect_command(*args, stderr); });
}

}  // namespace anomnovic::component
