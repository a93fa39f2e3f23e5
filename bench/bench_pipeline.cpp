// bench_pipeline.cpp: `anomnovic bench pipeline`: Pipeline::process on recorded or synthetic
// frames, in-process, no DDS.
//
// Method: configure the pipeline from the component's YAML (--config) or a model directory
// (--model); load the frames into memory (at most kMaxDistinctFrames distinct ones, cycled);
// warm up; then alternate blocks of --block frames: ours (process() + publish-prep), then the
// libtorch baseline on the same frames, until ours has --frames samples. Per frame and stage:
// Pipeline's StageTimes; publish-prep (the Detection2DArray CDR written into a preallocated
// buffer, as the DDS component's writer does) and total (process() + publish-prep) by the
// bench's clock. Over our blocks only: heap calls in every thread (malloc & co. are counted by
// an interposer linked into this executable, switched on around process() and publish-prep),
// getrusage deltas for the process and for the calling thread.
#include "bench_pipeline.hpp"

#include <sys/resource.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <string>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "report.hpp"
#include "stats.hpp"
#include "test_frames.hpp"
#include "torch_baseline.hpp"

#ifdef ANOMNOVIC_BENCH_WITH_DDS
#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastcdr/exceptions/NotEnoughMemoryException.h>

#include "anomnovic/component/node_config.hpp"
#include "vision_msgs/msg/Detection2DArray.h"
#endif

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include <torch/torch.h>
#include <torch/version.h>

#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/training/torch_clip.hpp"
#include "torch_decoder.hpp"
#endif

namespace anomnovic::bench {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;
using component::Box;
using component::Detections;
using component::FrameView;
using component::Pipeline;
using component::PipelineConfig;

constexpr int kMaxDistinctFrames = 32;  // frames kept in memory (1920x1440 rgb8: 8 MB each)
constexpr double kMatchIou = 0.5;       // a baseline box matches one of ours at IoU >= this

struct Args {
  std::string config;
  std::string model;
  std::string classifier;  // classifier model directory (with --model)
  std::string images;
  std::string video;
  std::string size;  // synthetic frame size WxH
  int frames = 200;
  int warmup = 10;
  int block = 10;
  int threads = 0;  // 0: the config's
  std::string cpus;
  std::string isa;
  std::string baseline = "libtorch";
  std::string json;
  std::string plots;
  double budget_ms = 0;
  bool fail_over_budget = false;
  bool no_reexec = false;
};

double ms_between(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}

int usage_error(const std::string& m) {
  std::fprintf(stderr, "anomnovic bench pipeline: %s\n", m.c_str());
  return 2;
}
int failure(const std::string& m) {
  std::fprintf(stderr, "anomnovic bench pipeline: %s\n", m.c_str());
  return 1;
}

// ---- frames ----------------------------------------------------------------------------------

struct FrameSet {
  std::vector<component::RgbImage> frames;
  std::vector<std::string> names;  // file name or "synthetic seed N" / "video frame N"
  std::string source;              // for the report
};

bool image_extension(const fs::path& p) {
  std::string e = p.extension().string();
  std::transform(e.begin(), e.end(), e.begin(), [](unsigned char c) { return std::tolower(c); });
  for (const char* x :
       {".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"}) {
    if (e == x) return true;
  }
  return false;
}

runtime::Expected<FrameSet> load_images(const std::string& dir, int limit) {
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) {
    return runtime::make_error(runtime::Status::kNotFound, "--images " + dir + ": not a folder");
  }
  std::vector<fs::path> files;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    if (e.is_regular_file() && image_extension(e.path())) files.push_back(e.path());
  }
  std::sort(files.begin(), files.end());
  if (files.empty()) {
    return runtime::make_error(runtime::Status::kNotFound,
                               "--images " + dir +
                                   ": no image files (.png, .jpg, .jpeg, .bmp, .ppm, .pgm, .tif, "
                                   ".webp) in it");
  }
  FrameSet s;
  for (const fs::path& f : files) {
    if (static_cast<int>(s.frames.size()) >= limit) break;
    auto img = component::read_rgb(f.string());
    if (!img) return img.error();
    s.frames.push_back(std::move(*img));
    s.names.push_back(f.filename().string());
  }
  s.source = "images from " + dir + " (" + std::to_string(s.frames.size()) + " of " +
             std::to_string(files.size()) + " files, in name order, cycled)";
  return s;
}

runtime::Expected<FrameSet> load_video(const std::string& path, int limit) {
  std::error_code ec;
  if (!fs::is_regular_file(path, ec)) {
    return runtime::make_error(runtime::Status::kNotFound, "--video " + path + ": no such file");
  }
  cv::VideoCapture cap(path);
  if (!cap.isOpened()) {
    return runtime::make_error(runtime::Status::kParseError,
                               "--video " + path + ": OpenCV cannot open it as a video");
  }
  FrameSet s;
  cv::Mat bgr, rgb;
  while (static_cast<int>(s.frames.size()) < limit && cap.read(bgr) && !bgr.empty()) {
    if (bgr.channels() == 1) {
      cv::cvtColor(bgr, rgb, cv::COLOR_GRAY2RGB);
    } else {
      cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    }
    component::RgbImage im;
    im.width = rgb.cols;
    im.height = rgb.rows;
    im.pixels.assign(rgb.data, rgb.data + rgb.total() * 3);
    s.names.push_back("video frame " + std::to_string(s.frames.size()));
    s.frames.push_back(std::move(im));
  }
  if (s.frames.empty()) {
    return runtime::make_error(runtime::Status::kParseError,
                               "--video " + path + ": no frame could be decoded");
  }
  s.source = "video " + path + " (first " + std::to_string(s.frames.size()) + " frames, cycled)";
  return s;
}

// Seeded noise frames with a bright block (tests/support/test_frames.hpp's blob frame).
FrameSet synthetic_frames(int w, int h, int count) {
  FrameSet s;
  for (int i = 0; i < count; ++i) {
    component::RgbImage im;
    im.width = w;
    im.height = h;
    im.pixels = testing::blob_frame_rgb(w, h, 1000u + static_cast<unsigned>(i));
    s.frames.push_back(std::move(im));
    s.names.push_back("synthetic seed " + std::to_string(1000 + i));
  }
  s.source = "synthetic " + std::to_string(w) + "x" + std::to_string(h) + " (" +
             std::to_string(count) + " seeded noise frames with a bright block, cycled)";
  return s;
}

FrameView view_of(const component::RgbImage& im) {
  return FrameView{im.width, im.height, component::PixelFormat::kRgb8,
                   static_cast<std::size_t>(im.width) * 3, im.pixels.data()};
}

// ---- publish-prep: the Detection2DArray CDR ---------------------------------------------------

#ifdef ANOMNOVIC_BENCH_WITH_DDS
constexpr std::size_t kCdrFixed = 1024;         // header, lengths, alignment
constexpr std::size_t kCdrPerDetection = 1024;  // >= one Detection2D

// The CDR of vision_msgs/Detection2DArray for `d` (one hypothesis per box: the classifier's noun
// and detection_score for classified boxes, else "object" and the anomaly score; identity pose,
// zero covariance), field by field as the DDS component's writer (dds_node.cpp,
// Detection2DArrayOutType) writes it; returns the byte count, 0 if it does not fit. No heap
// allocation.
std::size_t write_detection2d_array(char* buf, std::size_t cap, std::int32_t sec,
                                    std::uint32_t nanosec, const char* frame_id,
                                    const Detections& d) noexcept {
  static const double kZeroCovariance[36] = {};
  try {
    eprosima::fastcdr::FastBuffer fb(buf, cap);
    eprosima::fastcdr::Cdr ser(fb, eprosima::fastcdr::Cdr::DEFAULT_ENDIAN,
                               eprosima::fastcdr::Cdr::DDS_CDR);
    ser.serialize_encapsulation();
    auto header = [&] {
      ser.serialize(sec);
      ser.serialize(nanosec);
      ser.serialize(frame_id);
    };
    header();
    ser.serialize(static_cast<std::uint32_t>(d.count));
    for (int i = 0; i < d.count; ++i) {
      const Box& b = d.boxes[static_cast<std::size_t>(i)];
      header();
      const char* class_id = "object";
      float score = b.score;
      if (i < d.classified && d.classes[static_cast<std::size_t>(i)].count > 0) {
        const component::NounResult& noun = d.classes[static_cast<std::size_t>(i)].best();
        class_id = noun.noun;
        score = component::detection_score(noun.score, b.score);
      }
      ser.serialize(static_cast<std::uint32_t>(1));
      ser.serialize(class_id);
      ser.serialize(static_cast<double>(score));
      for (int k = 0; k < 6; ++k) ser.serialize(0.0);
      ser.serialize(1.0);
      ser.serializeArray(kZeroCovariance, 36);
      ser.serialize(static_cast<double>(b.x) + 0.5 * b.w);
      ser.serialize(static_cast<double>(b.y) + 0.5 * b.h);
      ser.serialize(0.0);
      ser.serialize(static_cast<double>(b.w));
      ser.serialize(static_cast<double>(b.h));
      ser.serialize("");
    }
    return ser.getSerializedDataLength();
  } catch (...) {
    return 0;
  }
}

// Decodes the buffer with the generated type and checks it carries d's boxes.
std::string check_detection2d_array(char* buf, std::size_t len, const Detections& d) {
  try {
    eprosima::fastcdr::FastBuffer fb(buf, len);
    eprosima::fastcdr::Cdr cdr(fb, eprosima::fastcdr::Cdr::DEFAULT_ENDIAN,
                               eprosima::fastcdr::Cdr::DDS_CDR);
    cdr.read_encapsulation();
    vision_msgs::msg::Detection2DArray m;
    m.deserialize(cdr);
    if (m.detections().size() != static_cast<std::size_t>(d.count)) {
      return "decoded " + std::to_string(m.detections().size()) + " detections, expected " +
             std::to_string(d.count);
    }
    for (int i = 0; i < d.count; ++i) {
      const auto& bb = m.detections()[static_cast<std::size_t>(i)].bbox();
      const Box& b = d.boxes[static_cast<std::size_t>(i)];
      if (bb.size_x() != static_cast<double>(b.w) || bb.size_y() != static_cast<double>(b.h)) {
        return "detection " + std::to_string(i) + " decodes with another box size";
      }
      const auto& results = m.detections()[static_cast<std::size_t>(i)].results();
      const std::string want = i < d.classified && d.classes[static_cast<std::size_t>(i)].count > 0
                                   ? std::string(d.classes[static_cast<std::size_t>(i)].best().noun)
                                   : std::string("object");
      if (results.size() != 1 || results[0].hypothesis().class_id() != want) {
        return "detection " + std::to_string(i) + " decodes without class_id '" + want + "'";
      }
    }
  } catch (const std::exception& e) {
    return std::string("cannot decode: ") + e.what();
  }
  return "";
}
#endif

// ---- box agreement ---------------------------------------------------------------------------

float iou(const Box& a, const Box& b) {
  const float ix = std::max(0.0f, std::min(a.x + a.w, b.x + b.w) - std::max(a.x, b.x));
  const float iy = std::max(0.0f, std::min(a.y + a.h, b.y + b.h) - std::max(a.y, b.y));
  const float inter = ix * iy;
  const float uni = a.w * a.h + b.w * b.h - inter;
  return uni > 0 ? inter / uni : 0.0f;
}

// Greedy one-to-one matching (ours in score order, best unmatched IoU >= kMatchIou).
int match_boxes(const Box* ours, int n_ours, const Box* theirs, int n_theirs,
                std::vector<char>& used) {
  used.assign(static_cast<std::size_t>(n_theirs), 0);
  int matched = 0;
  for (int i = 0; i < n_ours; ++i) {
    int best = -1;
    float best_iou = static_cast<float>(kMatchIou);
    for (int j = 0; j < n_theirs; ++j) {
      const float v = iou(ours[i], theirs[j]);
      if (!used[static_cast<std::size_t>(j)] && v >= best_iou) {
        best = j;
        best_iou = v;
      }
    }
    if (best >= 0) {
      used[static_cast<std::size_t>(best)] = 1;
      ++matched;
    }
  }
  return matched;
}

// ---- rusage ----------------------------------------------------------------------------------

struct Usage {
  long minflt = 0, majflt = 0, nvcsw = 0, nivcsw = 0;
};
Usage usage(int who) {
  rusage r{};
  getrusage(who, &r);
  return {r.ru_minflt, r.ru_majflt, r.ru_nvcsw, r.ru_nivcsw};
}
void accumulate(Usage& acc, const Usage& a, const Usage& b) {
  acc.minflt += b.minflt - a.minflt;
  acc.majflt += b.majflt - a.majflt;
  acc.nvcsw += b.nvcsw - a.nvcsw;
  acc.nivcsw += b.nivcsw - a.nivcsw;
}
nlohmann::json usage_json(const Usage& u, int frames) {
  const double n = frames > 0 ? frames : 1;
  return {{"minor_faults_per_frame", u.minflt / n},
          {"major_faults_per_frame", u.majflt / n},
          {"voluntary_context_switches_per_frame", u.nvcsw / n},
          {"involuntary_context_switches_per_frame", u.nivcsw / n},
          {"minor_faults", u.minflt},
          {"major_faults", u.majflt},
          {"voluntary_context_switches", u.nvcsw},
          {"involuntary_context_switches", u.nivcsw}};
}

// ---- libtorch baseline -----------------------------------------------------------------------

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
// The obvious alternative: OpenCV resize (INTER_AREA shrinking, INTER_LINEAR enlarging) and
// torch ops for the normalisation, TorchMae on the same weights, our Localizer on its output.
struct TorchPipeline {
  std::shared_ptr<training::TorchMae> mae;
  torch::Tensor mean, std;  // [3, 1, 1]
  std::optional<component::Localizer> localizer;
  int size = 0;
  cv::Mat resized;
  Detections dets;
  // With a classifier: crops by our Cropper (same code and config as the classifier's) on our
  // boxes of the same frame, the image tower (training/torch_clip) on the tower's own weights,
  // and NOVIC's beam search in libtorch (torch_decoder.hpp) on the decoder's weights and the
  // classifier's guide trie, fed the libtorch tower's embeddings.
  bool tower = false;
  runtime::ClipTowerConfig tower_cfg;
  training::TowerWeights tower_w;
  std::optional<component::Cropper> cropper;
  std::vector<float> crops;           // [max_crops][3][S][S]
  std::optional<TorchNovic> decoder;  // unset: no decoder baseline (decoder_note says why)
  std::string decoder_note;
  const runtime::TokenTrie* trie = nullptr;
  int beam = 0;
  int shifts = 1;  // the pipeline's MAE window ensemble (training::shift_ensemble); size = its map
  std::vector<int> top1;  // guide target of the top beam per crop of the last classify
};

runtime::Expected<std::unique_ptr<TorchPipeline>> make_torch_pipeline(const Pipeline& p) {
  auto t = std::make_unique<TorchPipeline>();
  const runtime::MaeConfig& mc = p.mae_config();
  t->mae = std::make_shared<training::TorchMae>(to_torch_config(mc), 1);
  t->mae->eval();
  if (auto r = load_into_torch(*t->mae, p.config().model_dir); !r) return r.error();
  t->mean = torch::tensor({mc.input_mean[0], mc.input_mean[1], mc.input_mean[2]}).view({3, 1, 1});
  t->std = torch::tensor({mc.input_std[0], mc.input_std[1], mc.input_std[2]}).view({3, 1, 1});
  t->shifts = p.shifts().per_axis();
  t->size = p.shifts().map_size();
  auto loc =
      component::Localizer::configure(p.config().localize, t->size, p.config().max_detections);
  if (!loc) return loc.error();
  t->localizer.emplace(std::move(*loc));
  t->dets.boxes.resize(static_cast<std::size_t>(p.config().max_detections));
  if (p.classifier() != nullptr) {
    t->tower_cfg = p.classifier()->tower_config();
    const std::string file = p.config().classifier_dir + "/tower/visual.safetensors";
    auto st = runtime::SafeTensors::open(file);
    if (!st) return st.error();
    auto w = training::load_tower_weights(t->tower_cfg, *st);
    if (!w) return runtime::make_error(w.error().code, file + ": " + w.error().message);
    t->tower_w = std::move(*w);
    t->tower = true;
    const component::Classifier& cls = *p.classifier();
    const component::ClassifierOptions& o = cls.options();
    component::CropConfig cc = o.crop;  // as Classifier::configure sets up its Cropper
    cc.mean = t->tower_cfg.input_mean;
    cc.std = t->tower_cfg.input_std;
    cc.max_frame_width = o.max_frame_width;
    cc.max_frame_height = o.max_frame_height;
    auto cr = component::Cropper::configure(cc, cls.max_crops(), t->tower_cfg.image_size);
    if (!cr) return cr.error();
    t->cropper.emplace(std::move(*cr));
    const int s = t->tower_cfg.image_size;
    t->crops.resize(static_cast<std::size_t>(cls.max_crops()) * 3 * s * s);
    if (o.mode == component::ClassifierMode::kRenorm || o.temperature != 1.0f) {
      t->decoder_note = "the libtorch beam search implements guide 'p' at temperature 1 only";
    } else {
      const std::string dfile = p.config().classifier_dir + "/model.safetensors";
      auto dst = runtime::SafeTensors::open(dfile);
      if (!dst) return dst.error();
      auto d = TorchNovic::load(cls.decoder_config(), *dst);
      if (!d) return runtime::make_error(d.error().code, dfile + ": " + d.error().message);
      t->decoder.emplace(std::move(*d));
      t->trie = &cls.guide_trie();
      t->beam = o.mode == component::ClassifierMode::kGreedy ? 1 : o.beam;
    }
  }
  return t;
}

struct TorchClassTimes {
  double crops = 0, tower = 0, decoder = 0;
};

// The classifier baseline on boxes[0 .. min(count, max_crops)) of `im`: our Cropper, the
// libtorch tower, the libtorch beam search (when t.decoder); t.top1 gets the top-1 targets.
TorchClassTimes run_torch_classifier(TorchPipeline& t, const component::RgbImage& im,
                                     const Box* boxes, int count) {
  torch::NoGradGuard no_grad;
  TorchClassTimes r;
  t.top1.clear();
  const int n = std::min(count, t.cropper->max_batch());
  if (n <= 0) return r;
  const auto t0 = Clock::now();
  const int made = t.cropper->run(im.pixels.data(), im.width, im.height, boxes, n, t.crops.data());
  const auto t1 = Clock::now();
  if (made != n) return r;
  const int s = t.tower_cfg.image_size;
  const torch::Tensor x = torch::from_blob(t.crops.data(), {n, 3, s, s}, torch::kFloat32);
  const torch::Tensor e = training::torch_tower_forward(t.tower_cfg, t.tower_w, x).contiguous();
  const auto t2 = Clock::now();
  r.crops = ms_between(t0, t1);
  r.tower = ms_between(t1, t2);
  if (t.decoder) {
    const std::vector<std::vector<int>> best = t.decoder->beam_search(e, t.beam, *t.trie);
    r.decoder = ms_between(t2, Clock::now());
    for (const std::vector<int>& seq : best) t.top1.push_back(trie_target(*t.trie, seq));
  }
  return r;
}

struct TorchTimes {
  double preprocess, mae, localize, total;
};

TorchTimes run_torch(TorchPipeline& t, const component::RgbImage& im) {
  torch::NoGradGuard no_grad;
  const auto t0 = Clock::now();
  const cv::Mat src(im.height, im.width, CV_8UC3, const_cast<std::uint8_t*>(im.pixels.data()));
  const bool shrink = im.width >= t.size && im.height >= t.size;
  cv::resize(src, t.resized, cv::Size(t.size, t.size), 0, 0,
             shrink ? cv::INTER_AREA : cv::INTER_LINEAR);
  torch::Tensor x = torch::from_blob(t.resized.data, {t.size, t.size, 3}, torch::kUInt8)
                        .permute({2, 0, 1})
                        .to(torch::kFloat32)
                        .div_(255.0)
                        .sub_(t.mean)
                        .div_(t.std)
                        .unsqueeze(0)
                        .contiguous();
  const auto t1 = Clock::now();
  torch::Tensor y = training::shift_ensemble(*t.mae, x, t.shifts).contiguous();
  const auto t2 = Clock::now();
  const int n = t.localizer->run(y.data_ptr<float>(), x.data_ptr<float>(), im.width, im.height,
                                 t.dets.boxes.data());
  t.dets.count = std::max(n, 0);
  const auto t3 = Clock::now();
  return {ms_between(t0, t1), ms_between(t1, t2), ms_between(t2, t3), ms_between(t0, t3)};
}
#endif

// ---- run -------------------------------------------------------------------------------------

const char* kStageNames[] = {"preprocess", "mae",     "localize",     "crops",
                             "tower",      "decoder", "publish_prep", "total"};
constexpr int kStages = 8;
enum StageIndex { kPre, kMae, kLoc, kCrops, kTower, kDecoder, kPublish, kTotal };

int run(const Args& a) {
  // Configuration: the component's YAML, or a model directory with its localize.json.
  PipelineConfig pc;
  double budget_ms = a.budget_ms;
  bool size_from_config = false;
  if (!a.config.empty()) {
#ifdef ANOMNOVIC_BENCH_WITH_DDS
    auto nc = component::load_node_config(a.config);
    if (!nc) return usage_error(nc.error().message);
    pc = nc->pipeline;
    size_from_config = true;
    if (budget_ms <= 0) budget_ms = nc->latency_budget_ms;  // health.latency_budget_ms
#else
    return usage_error(
        "--config needs the DDS component (this build has ANOMNOVIC_WITH_DDS=OFF); "
        "use --model DIR");
#endif
  } else {
    pc.model_dir = a.model;
    pc.classifier_dir = a.classifier;
    auto lc = component::model_localize_config(a.model);
    if (!lc) return usage_error(lc.error().message);
    pc.localize = *lc;
  }
  if (a.fail_over_budget && budget_ms <= 0) {
    return usage_error(
        "--fail-over-budget needs a budget (--budget-ms, or health.latency_budget_ms in --config)");
  }
  if (a.threads > 0) pc.threads = a.threads;
  if (!a.cpus.empty()) {
    pc.cpus.clear();
    if (!runtime::parse_cpu_list(a.cpus, &pc.cpus)) {
      return usage_error("--cpus: cannot parse '" + a.cpus + "' (expected e.g. 0,1 or 0-1)");
    }
  }
  if (!a.isa.empty()) pc.isa = a.isa;

  // Frames.
  const int distinct = std::min(kMaxDistinctFrames, std::max(1, a.frames + a.warmup));
  FrameSet fs;
  if (!a.images.empty()) {
    auto s = load_images(a.images, distinct);
    if (!s) return failure(s.error().message);
    fs = std::move(*s);
  } else if (!a.video.empty()) {
    auto s = load_video(a.video, distinct);
    if (!s) return failure(s.error().message);
    fs = std::move(*s);
  } else {
    int w = 1920, h = 1440;
    if (!a.size.empty()) {
      char x = 0;
      char rest = 0;
      if (std::sscanf(a.size.c_str(), "%d%c%d%c", &w, &x, &h, &rest) != 3 || x != 'x' || w < 1 ||
          h < 1 || w > 16384 || h > 16384) {
        return usage_error("--size: expected WxH (1..16384 each, e.g. 1920x1440), got '" + a.size +
                           "'");
      }
    } else if (size_from_config) {
      w = pc.max_frame_width;
      h = pc.max_frame_height;
    }
    fs = synthetic_frames(w, h, std::min(distinct, 4));
  }
  if (a.config.empty()) {
    // --model: the frames set the accepted size.
    pc.max_frame_width = 1;
    pc.max_frame_height = 1;
    for (const auto& f : fs.frames) {
      pc.max_frame_width = std::max(pc.max_frame_width, f.width);
      pc.max_frame_height = std::max(pc.max_frame_height, f.height);
    }
  } else {
    for (std::size_t i = 0; i < fs.frames.size(); ++i) {
      if (fs.frames[i].width > pc.max_frame_width || fs.frames[i].height > pc.max_frame_height) {
        return failure(fs.names[i] + ": " + std::to_string(fs.frames[i].width) + "x" +
                       std::to_string(fs.frames[i].height) + " is larger than " + a.config +
                       "'s pipeline.max_frame_width x max_frame_height (" +
                       std::to_string(pc.max_frame_width) + "x" +
                       std::to_string(pc.max_frame_height) + ")");
      }
    }
  }

  const ThreadPlacement start_placement = current_thread_placement("caller");
  auto pr = Pipeline::configure(pc);
  if (!pr) return failure(pr.error().message);
  Pipeline& p = *pr;
  Detections dets = p.make_detections();
  const runtime::MaeConfig& mc = p.mae_config();
  const char* isa = kernels::to_string(p.isa());

  std::printf(
      "anomnovic bench pipeline: MAE %d px (enc %d x %d, dec %d x %d), %.2f GFLOP; %d threads%s; "
      "isa %s\nframes: %s\n",
      mc.image_size, mc.enc_depth, mc.enc_width, mc.dec_depth, mc.dec_width, mc.flops() / 1e9,
      p.threads(), pc.cpus.empty() ? " (unpinned)" : (" on cpus " + a.cpus).c_str(), isa,
      fs.source.c_str());

  // Baseline.
  bool with_torch = false;
  std::string baseline_note;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  std::unique_ptr<TorchPipeline> tp;
  if (a.baseline == "libtorch") {
    torch::set_num_threads(p.threads());
    auto t = make_torch_pipeline(p);
    if (!t) return failure("libtorch baseline: " + t.error().message);
    tp = std::move(*t);
    with_torch = true;
  }
#else
  if (a.baseline == "libtorch") {
    baseline_note = "not built (libtorch-dev missing at configure time)";
    std::printf("libtorch baseline: %s\n", baseline_note.c_str());
  }
#endif

  // Publish-prep buffer, preallocated.
#ifdef ANOMNOVIC_BENCH_WITH_DDS
  std::vector<char> cdr(kCdrFixed + kCdrPerDetection * static_cast<std::size_t>(dets.boxes.size()));
#endif
  std::size_t cdr_len = 0;
  auto publish_prep = [&](const Detections& d) noexcept {
#ifdef ANOMNOVIC_BENCH_WITH_DDS
    timespec ts{};
    clock_gettime(CLOCK_REALTIME, &ts);
    cdr_len = write_detection2d_array(cdr.data(), cdr.size(), static_cast<std::int32_t>(ts.tv_sec),
                                      static_cast<std::uint32_t>(ts.tv_nsec), "bench", d);
#else
    (void)d;
#endif
  };

  // Warm-up (both engines).
  const std::size_t nf = fs.frames.size();
  for (int i = 0; i < a.warmup; ++i) {
    const auto st = p.process(view_of(fs.frames[static_cast<std::size_t>(i) % nf]), dets);
    if (st != component::ProcessStatus::kOk) {
      return failure(fs.names[static_cast<std::size_t>(i) % nf] +
                     ": process: " + component::to_string(st));
    }
    publish_prep(dets);
  }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  for (int i = 0; with_torch && i < std::max(1, a.warmup / 2); ++i) {
    const component::RgbImage& im = fs.frames[static_cast<std::size_t>(i) % nf];
    run_torch(*tp, im);
    if (tp->tower) run_torch_classifier(*tp, im, tp->dets.boxes.data(), tp->dets.count);
  }
#endif

  // The heap counter must see heap calls, or its zero below would mean nothing.
  {
    const std::uint64_t before = testing::heap_allocations();
    testing::set_heap_counting(true);
    void* volatile probe = std::malloc(64);
    testing::set_heap_counting(false);
    std::free(probe);
    if (testing::heap_allocations() != before + 1) {
      return failure("the heap-call counter did not count a malloc (interposer not linked?)");
    }
  }

  // Timed loop.
  const std::size_t n = static_cast<std::size_t>(a.frames);
  std::vector<std::vector<double>> ours(kStages), theirs(kStages);
  for (auto& v : ours) v.reserve(n);
  for (auto& v : theirs) v.reserve(n);
  std::vector<double> boxes_per_frame;
  boxes_per_frame.reserve(n);
  // Our boxes of the current block, compared with the baseline's on the same frames.
  std::vector<std::vector<Box>> block_boxes(static_cast<std::size_t>(a.block),
                                            std::vector<Box>(dets.boxes.size()));
  std::vector<int> block_counts(static_cast<std::size_t>(a.block), 0);
  // With a classifier: our top-1 guide target per classified box of the block's frames (-1: no
  // noun), compared with the libtorch decoder's.
  const component::Classifier* cls = p.classifier();
  const std::size_t max_crops = cls != nullptr ? static_cast<std::size_t>(cls->max_crops()) : 0;
  std::vector<std::vector<int>> block_top1(static_cast<std::size_t>(a.block),
                                           std::vector<int>(max_crops, -1));
  std::vector<int> block_ncrops(static_cast<std::size_t>(a.block), 0);
  long long top1_compared = 0, top1_same = 0;
  std::vector<char> used;
  long long match_ours = 0, match_theirs = 0, matched = 0, frames_compared = 0,
            frames_identical_count = 0;
  std::uint64_t allocs = 0;
  Usage self_acc, thread_acc;
  double timed_wall_ms = 0;
  std::size_t next = static_cast<std::size_t>(a.warmup);
  while (ours[kTotal].size() < n) {
    const std::size_t first = next;
    const int this_block =
        static_cast<int>(std::min<std::size_t>(a.block, n - ours[kTotal].size()));
    const Usage s0 = usage(RUSAGE_SELF), th0 = usage(RUSAGE_THREAD);
    const auto b0 = Clock::now();
    for (int k = 0; k < this_block; ++k) {
      const component::RgbImage& im = fs.frames[(first + static_cast<std::size_t>(k)) % nf];
      const FrameView v = view_of(im);
      const std::uint64_t a0 = testing::heap_allocations();
      testing::set_heap_counting(true);
      const auto t0 = Clock::now();
      const auto st = p.process(v, dets);
      const auto t1 = Clock::now();
      publish_prep(dets);
      const auto t2 = Clock::now();
      testing::set_heap_counting(false);
      allocs += testing::heap_allocations() - a0;
      if (st != component::ProcessStatus::kOk) {
        return failure(fs.names[(first + static_cast<std::size_t>(k)) % nf] +
                       ": process: " + component::to_string(st));
      }
      const component::StageTimes& t = dets.times;
      ours[kPre].push_back(t.preprocess_ms);
      ours[kMae].push_back(t.mae_ms);
      ours[kLoc].push_back(t.localize_ms);
      ours[kCrops].push_back(t.crops_ms);
      ours[kTower].push_back(t.tower_ms);
      ours[kDecoder].push_back(t.decoder_ms);
      ours[kPublish].push_back(ms_between(t1, t2));
      ours[kTotal].push_back(ms_between(t0, t2));
      boxes_per_frame.push_back(dets.count);
      std::copy(dets.boxes.begin(), dets.boxes.end(),
                block_boxes[static_cast<std::size_t>(k)].begin());
      block_counts[static_cast<std::size_t>(k)] = dets.count;
      if (max_crops > 0) {
        std::vector<int>& top = block_top1[static_cast<std::size_t>(k)];
        for (int i = 0; i < dets.classified; ++i) {
          const component::CropClass& c = dets.classes[static_cast<std::size_t>(i)];
          top[static_cast<std::size_t>(i)] = c.count > 0 ? c.best().index : -1;
        }
        block_ncrops[static_cast<std::size_t>(k)] = dets.classified;
      }
    }
    timed_wall_ms += ms_between(b0, Clock::now());
    accumulate(self_acc, s0, usage(RUSAGE_SELF));
    accumulate(thread_acc, th0, usage(RUSAGE_THREAD));
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
    for (int k = 0; with_torch && k < this_block; ++k) {
      const TorchTimes tt = run_torch(*tp, fs.frames[(first + static_cast<std::size_t>(k)) % nf]);
      theirs[kPre].push_back(tt.preprocess);
      theirs[kMae].push_back(tt.mae);
      theirs[kLoc].push_back(tt.localize);
      if (tp->tower) {
        // On our boxes (the same crops as ours), so the stages compare like for like.
        const int nc = block_ncrops[static_cast<std::size_t>(k)];
        const TorchClassTimes ct =
            run_torch_classifier(*tp, fs.frames[(first + static_cast<std::size_t>(k)) % nf],
                                 block_boxes[static_cast<std::size_t>(k)].data(), nc);
        theirs[kCrops].push_back(ct.crops);
        theirs[kTower].push_back(ct.tower);
        if (tp->decoder) {
          theirs[kDecoder].push_back(ct.decoder);
          theirs[kTotal].push_back(tt.total + ct.crops + ct.tower + ct.decoder);
          const std::vector<int>& ot = block_top1[static_cast<std::size_t>(k)];
          for (int i = 0; i < nc && i < static_cast<int>(tp->top1.size()); ++i) {
            ++top1_compared;
            top1_same += ot[static_cast<std::size_t>(i)] >= 0 &&
                         ot[static_cast<std::size_t>(i)] == tp->top1[static_cast<std::size_t>(i)];
          }
        }
      } else {
        theirs[kTotal].push_back(tt.total);
      }
      const int no = block_counts[static_cast<std::size_t>(k)], nt = tp->dets.count;
      const int m = match_boxes(block_boxes[static_cast<std::size_t>(k)].data(), no,
                                tp->dets.boxes.data(), nt, used);
      match_ours += no;
      match_theirs += nt;
      matched += m;
      ++frames_compared;
      if (m == no && m == nt) ++frames_identical_count;
    }
#endif
    next += static_cast<std::size_t>(this_block);
  }

  // Results.
  const bool classifier = !p.config().classifier_dir.empty();
  std::vector<StageRow> rows;
  std::vector<std::string> stage_names;
  for (int s = 0; s < kStages; ++s) {
    const bool classifier_stage = s == kCrops || s == kTower || s == kDecoder;
    if (classifier_stage && !classifier) continue;
    StageRow r;
    r.name = kStageNames[s];
    r.ms = summarize(ours[static_cast<std::size_t>(s)]);
    if (!theirs[static_cast<std::size_t>(s)].empty()) {
      r.has_baseline = true;
      r.baseline_ms = summarize(theirs[static_cast<std::size_t>(s)]);
    }
    rows.push_back(r);
    if (s != kTotal) stage_names.push_back(r.name);
  }
  const Summary total = summarize(ours[kTotal]);
  const double fps = timed_wall_ms > 0 ? 1000.0 * static_cast<double>(n) / timed_wall_ms : 0.0;
  const double allocs_per_frame = static_cast<double>(allocs) / static_cast<double>(n);
  const double boxes_mean = summarize(boxes_per_frame).mean;
  std::printf("\n");
  std::string table_note = "per stage, ms";
  if (with_torch) {
    table_note +=
        " (base = libtorch: OpenCV resize + torch normalise, TorchMae, our localizer on its "
        "output";
    if (classifier) {
      table_note +=
          "; crops: our Cropper on our boxes (same code, reused by the baseline); tower: "
          "torch_clip; decoder: NOVIC's beam search in libtorch, full recompute per step";
    }
    table_note += ")";
  }
  print_stage_table(stdout, table_note.c_str(), rows);
  std::printf("\nframes/s: %.1f (%zu frames, %.1f boxes/frame)\n", fps, n, boxes_mean);
  std::printf("heap allocations per frame (all threads, process + publish-prep): %.3f (%llu)\n",
              allocs_per_frame, static_cast<unsigned long long>(allocs));
  const double dn = static_cast<double>(n);
  std::printf(
      "per frame, process:       minor faults %.3f, major faults %.3f, voluntary cs %.3f, "
      "involuntary cs %.3f\n",
      self_acc.minflt / dn, self_acc.majflt / dn, self_acc.nvcsw / dn, self_acc.nivcsw / dn);
  std::printf(
      "per frame, caller thread: minor faults %.3f, major faults %.3f, voluntary cs %.3f, "
      "involuntary cs %.3f\n",
      thread_acc.minflt / dn, thread_acc.majflt / dn, thread_acc.nvcsw / dn,
      thread_acc.nivcsw / dn);
  std::string decoder_note;
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  if (with_torch && tp->tower && !tp->decoder) decoder_note = tp->decoder_note;
#endif
  std::string cls_baseline;
  if (with_torch && classifier) {
    cls_baseline = decoder_note.empty()
                       ? "crops: our Cropper on our boxes (same code); tower: libtorch "
                         "(training/torch_clip) on those crops; decoder: NOVIC's beam search in "
                         "libtorch on the libtorch tower's embeddings, same weights and guide trie"
                       : "crops: our Cropper on our boxes (same code); tower: libtorch "
                         "(training/torch_clip) on those crops; decoder: not available (" +
                             decoder_note + "), so no baseline total";
  }
  std::printf("classifier stages (crops, tower, decoder): %s%s%s\n",
              classifier ? "configured" : "not configured",
              !with_torch  ? ""
              : classifier ? "; baseline: "
                           : "; classifier baseline: not available",
              cls_baseline.c_str());
  if (with_torch && classifier && decoder_note.empty()) {
    std::printf("top-1 noun libtorch vs ours: the same for %lld of %lld crops\n", top1_same,
                top1_compared);
  }
  if (with_torch) {
    std::printf(
        "boxes libtorch vs ours (IoU >= %.1f, one-to-one): %lld of %lld ours matched, libtorch "
        "%lld; frames with the same boxes: %lld of %lld\n",
        kMatchIou, matched, match_ours, match_theirs, frames_identical_count, frames_compared);
  }
  std::string cdr_check = "not built (ANOMNOVIC_WITH_DDS=OFF)";
#ifdef ANOMNOVIC_BENCH_WITH_DDS
  cdr_check =
      cdr_len == 0 ? "buffer too small" : check_detection2d_array(cdr.data(), cdr_len, dets);
  std::printf("publish-prep: vision_msgs/Detection2DArray CDR, %zu bytes last frame, %s\n", cdr_len,
              cdr_check.empty() ? "decodes with the generated type" : cdr_check.c_str());
  if (!cdr_check.empty()) return failure("publish-prep: " + cdr_check);
#endif

  const bool over_budget = budget_ms > 0 && total.p99 > budget_ms;
  if (budget_ms > 0) {
    std::printf("latency budget %.3f ms: total p99 %.3f ms, %s\n", budget_ms, total.p99,
                over_budget ? "OVER BUDGET" : "within");
  }

  // JSON.
  ThreadPlacement caller = current_thread_placement("caller (MAE worker 0)");
  if (!pc.cpus.empty()) caller.cpus = {pc.cpus[0]};
  std::vector<ThreadPlacement> threads = {caller};
  if (p.threads() > 1) {
    ThreadPlacement w;
    w.role = "MAE workers";
    w.threads = p.threads() - 1;
    if (!pc.cpus.empty()) {
      w.cpus.assign(pc.cpus.begin() + 1, pc.cpus.end());
      w.affinity = w.cpus;
    } else {
      w.affinity = start_placement.affinity;
    }
    threads.push_back(w);
  }
  nlohmann::json j = report_json("pipeline", isa, threads);
  j["config"] = {{"config_file", a.config},
                 {"model", pc.model_dir},
                 {"mae",
                  {{"image_size", mc.image_size},
                   {"patch_size", mc.patch_size},
                   {"enc_width", mc.enc_width},
                   {"enc_depth", mc.enc_depth},
                   {"dec_width", mc.dec_width},
                   {"dec_depth", mc.dec_depth},
                   {"gflop", mc.flops() / 1e9}}},
                 {"frames_source", fs.source},
                 {"frame_width", fs.frames[0].width},
                 {"frame_height", fs.frames[0].height},
                 {"frames", a.frames},
                 {"warmup", a.warmup},
                 {"block", a.block},
                 {"threads", p.threads()},
                 {"cpus", pc.cpus},
                 {"placement", runtime::to_string(pc.placement)},
                 {"max_detections", pc.max_detections},
                 {"classifier_configured", classifier}};
  j["stages"] = stage_rows_json(rows);
  j["frames_per_second"] = fps;
  j["boxes_per_frame_mean"] = boxes_mean;
  j["allocations_per_frame"] = allocs_per_frame;
  j["allocations_total"] = allocs;
  j["rusage"] = {{"process", usage_json(self_acc, a.frames)},
                 {"caller_thread", usage_json(thread_acc, a.frames)}};
  j["publish_prep"] = {{"message", "vision_msgs/Detection2DArray (CDR)"},
                       {"bytes_last_frame", cdr_len},
                       {"decode_check", cdr_check.empty() ? "ok" : cdr_check}};
  nlohmann::json base = {{"engine", a.baseline}, {"available", with_torch}};
  if (a.baseline == "libtorch" && !with_torch) base["reason"] = baseline_note;
  if (with_torch) {
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
    base["version"] = std::to_string(TORCH_VERSION_MAJOR) + "." +
                      std::to_string(TORCH_VERSION_MINOR) + "." +
                      std::to_string(TORCH_VERSION_PATCH);
#endif
    nlohmann::json compared = nlohmann::json::array();
    for (const StageRow& r : rows) {
      if (r.has_baseline) compared.push_back(r.name);
    }
    base["stages_compared"] = compared;
    base["box_match"] = {{"iou_threshold", kMatchIou},
                         {"frames_compared", frames_compared},
                         {"frames_with_same_boxes", frames_identical_count},
                         {"ours_boxes", match_ours},
                         {"baseline_boxes", match_theirs},
                         {"matched", matched}};
    base["classifier"] =
        classifier ? cls_baseline : std::string("not available: no classifier stage configured");
    if (classifier && decoder_note.empty()) {
      base["top1_match"] = {{"crops_compared", top1_compared}, {"same_top1_noun", top1_same}};
    }
  }
  j["baseline"] = base;
  j["budget"] = {{"budget_ms", budget_ms > 0 ? nlohmann::json(budget_ms) : nlohmann::json(nullptr)},
                 {"total_p99_ms", total.p99},
                 {"over_budget", over_budget}};
  j["total_samples_ms"] = ours[kTotal];
  if (!a.json.empty()) {
    if (auto r = write_json(a.json, j); !r) return failure(r.error().message);
  }

  // Plots.
  if (!a.plots.empty()) {
    std::error_code ec;
    fs::create_directories(a.plots, ec);
    if (ec) return failure("--plots " + a.plots + ": " + ec.message());
    PlotOptions o;
    o.budget_ms = budget_ms;
    o.title = "bench pipeline: total latency per frame (" + std::to_string(n) + " frames)";
    if (auto r = plot_histogram((fs::path(a.plots) / "histogram.png").string(), ours[kTotal], o);
        !r) {
      return failure(r.error().message);
    }
    std::vector<std::string> bars = {"anomnovic p50"};
    std::vector<std::vector<double>> values(1);
    for (const StageRow& r : rows) {
      if (r.name != "total") values[0].push_back(r.ms.p50);
    }
    if (with_torch) {
      bars.push_back("libtorch p50");
      values.emplace_back();
      for (const StageRow& r : rows) {
        if (r.name != "total") values[1].push_back(r.has_baseline ? r.baseline_ms.p50 : 0.0);
      }
    }
    o.title = "bench pipeline: p50 per stage";
    o.y_label = "ms";
    if (auto r = plot_stacked_bar((fs::path(a.plots) / "stages.png").string(), stage_names, bars,
                                  values, o);
        !r) {
      return failure(r.error().message);
    }
    std::vector<Series> series = {{"anomnovic total", ours[kTotal], {}}};
    if (with_torch) series.push_back({"libtorch total", theirs[kTotal], {}});
    o.title = "bench pipeline: latency over time";
    o.y_label.clear();
    if (auto r = plot_timeline((fs::path(a.plots) / "timeline.png").string(), series, o); !r) {
      return failure(r.error().message);
    }
    std::printf("plots: %s/{histogram,stages,timeline}.png\n", a.plots.c_str());
  }
  if (over_budget && a.fail_over_budget) return 3;
  return 0;
}

}  // namespace

runtime::Expected<ProcessingComparison> compare_processing(
    const component::PipelineConfig& pc, const std::vector<component::RgbImage>& frames, int count,
    int warmup, int block) {
  ProcessingComparison out;
  if (frames.empty() || count < 1 || block < 1) {
    return runtime::make_error(runtime::Status::kInvalidArgument,
                               "compare_processing: no frames or count/block < 1");
  }
  auto pr = Pipeline::configure(pc);
  if (!pr) return pr.error();
  Pipeline& p = *pr;
  Detections dets = p.make_detections();
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  torch::set_num_threads(p.threads());
  auto t = make_torch_pipeline(p);
  if (!t) return runtime::make_error(t.error().code, "libtorch baseline: " + t.error().message);
  TorchPipeline& tp = **t;
  if (tp.tower && !tp.decoder) {
    out.note = "no libtorch decoder baseline: " + tp.decoder_note;
  } else {
    out.available = true;
  }
#else
  out.note = "not built (libtorch-dev missing at configure time)";
#endif
  const std::size_t nf = frames.size();
  auto ours_one = [&](const component::RgbImage& im, double* ms) -> runtime::Result {
    const auto t0 = Clock::now();
    const auto st = p.process(view_of(im), dets);
    *ms = ms_between(t0, Clock::now());
    if (st != component::ProcessStatus::kOk) {
      return runtime::make_error(runtime::Status::kInvalidArgument,
                                 std::string("process: ") + component::to_string(st));
    }
    return {};
  };
  std::vector<double> ours, theirs;
  double ms = 0;
  for (int i = 0; i < warmup; ++i) {
    if (auto r = ours_one(frames[static_cast<std::size_t>(i) % nf], &ms); !r) return r.error();
  }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  auto theirs_one = [&](const component::RgbImage& im) {
    const TorchTimes tt = run_torch(tp, im);
    double total = tt.total;
    if (tp.tower) {
      // On our boxes of the same frame, as bench pipeline does.
      const TorchClassTimes ct = run_torch_classifier(tp, im, dets.boxes.data(), dets.classified);
      total += ct.crops + ct.tower + ct.decoder;
    }
    return total;
  };
  for (int i = 0; out.available && i < warmup; ++i) {
    const component::RgbImage& im = frames[static_cast<std::size_t>(i) % nf];
    if (auto r = ours_one(im, &ms); !r) return r.error();
    theirs_one(im);
  }
#endif
  std::size_t next = static_cast<std::size_t>(warmup);
  while (static_cast<int>(ours.size()) < count) {
    const int n = std::min(block, count - static_cast<int>(ours.size()));
    for (int k = 0; k < n; ++k) {
      if (auto r = ours_one(frames[(next + static_cast<std::size_t>(k)) % nf], &ms); !r) {
        return r.error();
      }
      ours.push_back(ms);
    }
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
    for (int k = 0; out.available && k < n; ++k) {
      const component::RgbImage& im = frames[(next + static_cast<std::size_t>(k)) % nf];
      if (tp.tower) {  // the classifier baseline runs on our boxes of this frame
        if (auto r = ours_one(im, &ms); !r) return r.error();
      }
      theirs.push_back(theirs_one(im));
    }
#endif
    next += static_cast<std::size_t>(n);
  }
  out.frames = count;
  out.ours = summarize(ours);
  if (!theirs.empty()) out.libtorch = summarize(theirs);
  return out;
}

int bench_pipeline_main(int argc, char** argv) {
  Args a;
  CLI::App app{"The frame pipeline in-process (no DDS): per-stage latency, allocations, faults"};
  auto* cfg = app.add_option("--config", a.config,
                             "The component's YAML config (model, localize, threads, cpus, ...)");
  auto* model = app.add_option("--model", a.model, "Model directory (instead of --config)");
  cfg->excludes(model);
  app.add_option("--classifier", a.classifier,
                 "With --model: a NOVIC classifier model directory (docs/novic.md); adds the "
                 "crops, tower and decoder stages")
      ->needs(model);
  auto* images = app.add_option("--images", a.images, "Frames from the image files of a folder");
  auto* video = app.add_option("--video", a.video, "Frames from a video file");
  images->excludes(video);
  app.add_option("--size", a.size,
                 "Synthetic frame size WxH (default 1920x1440; with --config its max frame size)")
      ->excludes(images)
      ->excludes(video);
  app.add_option("--frames", a.frames, "Timed frames (>= 100 for p99)")
      ->check(CLI::Range(1, 1000000));
  app.add_option("--warmup", a.warmup, "Untimed frames first")->check(CLI::Range(0, 100000));
  app.add_option("--block", a.block, "Frames per engine before switching")
      ->check(CLI::Range(1, 10000));
  app.add_option("--threads", a.threads, "MAE threads (default: the config's)")
      ->check(CLI::Range(1, 256));
  app.add_option("--cpus", a.cpus, "Pin: one CPU per thread, the caller first (e.g. 0,1)");
  app.add_option("--isa", a.isa, "scalar, avx2, avx512 (default: the config's or best)");
  app.add_option("--baseline", a.baseline, "libtorch or none")
      ->check(CLI::IsMember({"libtorch", "none"}));
  app.add_option("--json", a.json,
                 "Write the results as JSON (bench/schema/bench_pipeline.schema.json)");
  app.add_option("--plots", a.plots, "Write histogram.png, stages.png, timeline.png here");
  app.add_option("--budget-ms", a.budget_ms, "Latency budget for the total p99, ms")
      ->check(CLI::Range(0.0, 3600e3));
  app.add_flag("--fail-over-budget", a.fail_over_budget,
               "Exit 3 when the total p99 is above the budget");
  app.add_flag("--no-reexec", a.no_reexec,
               "Do not restart with OMP_WAIT_POLICY=PASSIVE and OPENBLAS_NUM_THREADS=threads");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  if (a.config.empty() && a.model.empty()) return usage_error("give --config FILE or --model DIR");
  if (a.baseline == "libtorch" && !a.no_reexec) {
    int threads = a.threads;
#ifdef ANOMNOVIC_BENCH_WITH_DDS
    if (threads == 0 && !a.config.empty()) {
      auto nc = component::load_node_config(a.config);
      if (!nc) return usage_error(nc.error().message);
      threads = nc->pipeline.threads;
    }
#endif
    reexec_with_torch_env("pipeline", std::max(threads, 1), argc, argv);
  }
  return run(a);
}

}  // namespace anomnovic::bench
