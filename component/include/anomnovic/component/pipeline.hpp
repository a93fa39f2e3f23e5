// pipeline.hpp: the frame pipeline as a library, no DDS needed: frame -> squash preprocess ->
// MAE -> localization -> boxes in frame pixels -> (optional) NOVIC crop classifier -> a noun per
// box, timed per stage.
//
//   PipelineConfig cfg;
//   cfg.model_dir = "models/workspace-mae-s";
//   auto p = Pipeline::configure(cfg);              // loads, plans and sizes everything
//   if (!p) { report(p.error().message); }
//   Detections dets = p->make_detections();         // output buffers, sized once
//   FrameView f{w, h, PixelFormat::kRgb8, step, data};
//   if (p->process(f, dets) == ProcessStatus::kOk) use(dets.boxes.data(), dets.count);
//
// process() does no heap allocation, takes no lock and does not throw. It runs the MAE on the
// pipeline's worker pool; the calling thread is worker 0. One process() at a time.
// The MAE runs as the window ensemble of localize.mae_shifts / mae_zoom (mae_shifts.hpp; 1 / 1 =
// the plain MAE); the frame is preprocessed to that ensemble's map size.
// Preprocessing is SquashPreprocessor (preprocess.hpp), the same code `anomnovic detect` runs
// through to_normalized_chw, so a frame gives the boxes detect gives for the same pixels.
//
// Classifier (PipelineConfig::classifier_dir set; classifier.hpp): the first
// min(count, classifier.max_crops) boxes (the best-scoring ones) are cropped from the
// full-resolution frame and classified in one tower batch and one beam search; their results
// are Detections::classes[i], Detections::classified says how many. Without a classifier,
// classes is empty and detections are class-agnostic ("object").
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/component/localize.hpp"
#include "anomnovic/component/mae_shifts.hpp"
#include "anomnovic/component/preprocess.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/status.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::component {

struct PipelineConfig {
  std::string model_dir;       // MAE model directory (config.json + model.safetensors)
  LocalizeConfig localize;     // thresholds etc. (docs/localization.md), incl. mae_shifts
  int max_detections = 32;     // boxes per frame, >= 1
  int max_frame_width = 1920;  // largest accepted frame, pixels
  int max_frame_height = 1080;
  std::string isa;         // "scalar" / "avx2" / "avx512"; empty: $ANOMNOVIC_ISA or best
  int threads = 1;         // MAE workers including the thread calling process()
  std::vector<int> cpus;   // empty: no pinning; else one CPU per worker
  bool pin_caller = true;  // with cpus: pin the thread calling configure() to cpus[0]
  runtime::Placement placement = runtime::Placement::kDynamic;
  // Optional NOVIC crop classifier: a classifier model directory (docs/novic.md); empty: none.
  std::string classifier_dir;
  // Its settings (max_crops, beam, mode, temperature, top_k, classes, crop geometry).
  // configure() overrides pool, isa, placement and the frame maximum with the pipeline's own.
  ClassifierOptions classifier;
};

// A frame in memory (see ImageView in preprocess.hpp): rgb8 / bgr8 / mono8, `step` bytes a row.
using FrameView = ImageView;

struct StageTimes {
  float preprocess_ms = 0.0f;
  float mae_ms = 0.0f;
  float localize_ms = 0.0f;
  float crops_ms = 0.0f;    // crop extraction + tower preprocessing (0 without a classifier)
  float tower_ms = 0.0f;    // the image tower over all crops as one batch (0 without one)
  float decoder_ms = 0.0f;  // beam search over all crops' beams together (0 without one)
  float total_ms = 0.0f;    // the whole process() call
};

struct Detections {
  int frame_width = 0;
  int frame_height = 0;
  int count = 0;           // valid entries of boxes
  std::vector<Box> boxes;  // size max_detections (make_detections()); best score first
  // With a classifier: size max_detections; classes[i] belongs to boxes[i] for i < classified
  // (= min(count, classifier max_crops)); entries [classified, count) have count 0. The box's
  // own score stays the anomaly score; the class score is classes[i].best().score / .prob.
  // Without a classifier: empty, classified 0.
  std::vector<CropClass> classes;
  int classified = 0;
  StageTimes times;
};

enum class ProcessStatus : std::uint8_t {
  kOk = 0,
  kBadFrame = 1,     // empty, above the configured maximum, or step < width * channels
  kSmallOutput = 2,  // out.boxes (or, with a classifier, out.classes) < max_detections entries
};
const char* to_string(ProcessStatus s) noexcept;

// Why a received frame is refused before it reaches the pipeline (sensor_msgs/Image fields).
enum class FrameReject : std::uint8_t {
  kNone = 0,
  kEncoding = 1,      // not rgb8 / bgr8 / mono8
  kZeroSize = 2,      // width or height 0
  kTooLarge = 3,      // width or height above the configured maximum
  kEmptyData = 4,     // no data bytes
  kStepTooSmall = 5,  // step < width * channels
  kSizeMismatch = 6,  // step * height (64-bit, no 32-bit wrap) != data size
};
inline constexpr int kFrameRejectReasons = 7;  // including kNone
// "encoding", "zero_size", ... (counter names in diagnostics); "none" for kNone.
const char* to_string(FrameReject r) noexcept;

// Checks a sensor_msgs/Image's header fields against its data size; on kNone sets *format.
FrameReject check_frame(std::uint32_t width, std::uint32_t height, std::string_view encoding,
                        std::uint32_t step, std::uint64_t data_size, int max_width, int max_height,
                        PixelFormat* format) noexcept;

class Pipeline {
 public:
  // Every error names the field (or the model file) and the bad value.
  static runtime::Expected<Pipeline> configure(const PipelineConfig& config);

  Pipeline(Pipeline&&) noexcept = default;
  Pipeline& operator=(Pipeline&&) noexcept = default;
  ~Pipeline() = default;

  // An output buffer with room for max_detections boxes (and their classes with a classifier;
  // allocates; call at configure time).
  Detections make_detections() const;

  ProcessStatus process(const FrameView& frame, Detections& out) noexcept;

  const runtime::MaeConfig& mae_config() const noexcept { return model_->config(); }
  const Localizer& localizer() const noexcept { return *localizer_; }
  const MaeShifts& shifts() const noexcept { return *shifts_; }  // the MAE window ensemble
  const runtime::MaeModel& model() const noexcept { return *model_; }
  const PipelineConfig& config() const noexcept { return config_; }
  kernels::Isa isa() const noexcept { return isa_; }
  int threads() const noexcept { return pool_->size(); }
  // Null without a classifier.
  const Classifier* classifier() const noexcept { return classifier_.get(); }

 private:
  Pipeline() = default;
  PipelineConfig config_;
  kernels::Isa isa_ = kernels::Isa::kScalar;
  std::unique_ptr<runtime::WorkerPool> pool_;
  std::unique_ptr<runtime::MaeModel> model_;
  std::optional<Localizer> localizer_;
  std::optional<MaeShifts> shifts_;
  std::vector<float> map_in_;  // [3][R][R] the preprocessed frame at the ensemble's map size
  std::optional<SquashPreprocessor> pre_;
  std::unique_ptr<Classifier> classifier_;
};

}  // namespace anomnovic::component
