// pipeline.cpp: see pipeline.hpp.
#include "anomnovic/component/pipeline.hpp"

#include <chrono>
#include <string>

namespace anomnovic::component {

using runtime::Status;

const char* to_string(ProcessStatus s) noexcept {
  switch (s) {
    case ProcessStatus::kOk:
      return "ok";
    case ProcessStatus::kBadFrame:
      return "bad frame";
    case ProcessStatus::kSmallOutput:
      return "output buffer smaller than max_detections";
  }
  return "?";
}

const char* to_string(FrameReject r) noexcept {
  switch (r) {
    case FrameReject::kNone:
      return "none";
    case FrameReject::kEncoding:
      return "encoding";
    case FrameReject::kZeroSize:
      return "zero_size";
    case FrameReject::kTooLarge:
      return "too_large";
    case FrameReject::kEmptyData:
      return "empty_data";
    case FrameReject::kStepTooSmall:
      return "step_too_small";
    case FrameReject::kSizeMismatch:
      return "size_mismatch";
  }
  return "?";
}

FrameReject check_frame(std::uint32_t width, std::uint32_t height, std::string_view encoding,
                        std::uint32_t step, std::uint64_t data_size, int max_width, int max_height,
                        PixelFormat* format) noexcept {
  PixelFormat f;
  if (!parse_pixel_format(encoding, &f)) return FrameReject::kEncoding;
  if (width == 0 || height == 0) return FrameReject::kZeroSize;
  if (width > static_cast<std::uint32_t>(max_width) ||
      height > static_cast<std::uint32_t>(max_height)) {
    return FrameReject::kTooLarge;
  }
  if (data_size == 0) return FrameReject::kEmptyData;
  if (static_cast<std::uint64_t>(step) <
      static_cast<std::uint64_t>(width) * static_cast<std::uint64_t>(channels(f))) {
    return FrameReject::kStepTooSmall;
  }
  // 64-bit product: step * height in uint32 can wrap around to the data size.
  if (static_cast<std::uint64_t>(step) * static_cast<std::uint64_t>(height) != data_size) {
    return FrameReject::kSizeMismatch;
  }
  *format = f;
  return FrameReject::kNone;
}

runtime::Expected<Pipeline> Pipeline::configure(const PipelineConfig& config) {
  const char* tag = "pipeline";
  if (config.max_detections < 1) {
    return runtime::make_error(Status::kInvalidArgument,
                               std::string(tag) + ": max_detections: expected >= 1, got " +
                                   std::to_string(config.max_detections));
  }
  if (config.max_frame_width < 1 || config.max_frame_height < 1) {
    return runtime::make_error(Status::kInvalidArgument,
                               std::string(tag) + ": max frame size: expected >= 1 x 1, got " +
                                   std::to_string(config.max_frame_width) + " x " +
                                   std::to_string(config.max_frame_height));
  }
  if (config.threads < 1) {
    return runtime::make_error(
        Status::kInvalidArgument,
        std::string(tag) + ": threads: expected >= 1, got " + std::to_string(config.threads));
  }
  Pipeline p;
  p.config_ = config;
  const char* isa_error = nullptr;
  if (!kernels::resolve_isa(config.isa, &p.isa_, &isa_error)) {
    return runtime::make_error(Status::kUnsupported, std::string(tag) + ": isa: " + isa_error);
  }
  runtime::WorkerPoolConfig pc;
  pc.threads = config.threads;
  pc.cpus = config.cpus;
  pc.pin_caller = config.pin_caller;
  auto pool = runtime::WorkerPool::create(pc);
  if (!pool) {
    return runtime::make_error(pool.error().code,
                               std::string(tag) + ": cpus / threads: " + pool.error().message);
  }
  p.pool_ = std::move(*pool);
  runtime::MaeOptions mo;
  mo.isa = p.isa_;
  mo.placement = config.placement;
  auto model = load_mae_with_shifts(config.model_dir, *p.pool_, mo, config.localize.mae_shifts,
                                    config.localize.mae_zoom);
  if (!model) {
    return runtime::make_error(
        model.error().code,
        std::string(tag) + ": model " + config.model_dir + ": " + model.error().message);
  }
  p.model_ = std::move(model->model);
  p.shifts_.emplace(std::move(model->shifts));
  const runtime::MaeConfig& mc = p.model_->config();
  if (mc.in_channels != 3 || mc.out_channels != 5) {
    return runtime::make_error(
        Status::kShapeMismatch,
        std::string(tag) + ": " + config.model_dir +
            "/config.json: expected in_channels 3 and out_channels 5 (RGB, table, anomaly), got " +
            std::to_string(mc.in_channels) + " and " + std::to_string(mc.out_channels));
  }
  const int map = p.shifts_->map_size();
  auto loc = Localizer::configure(config.localize, map, config.max_detections);
  if (!loc) {
    return runtime::make_error(loc.error().code,
                               std::string(tag) + ": localize: " + loc.error().message);
  }
  p.localizer_.emplace(std::move(*loc));
  p.map_in_.assign(static_cast<std::size_t>(3) * map * map, 0.0f);
  auto pre = SquashPreprocessor::configure(map, mc.input_mean, mc.input_std, config.max_frame_width,
                                           config.max_frame_height);
  if (!pre)
    return runtime::make_error(pre.error().code, tag + std::string(": ") + pre.error().message);
  p.pre_.emplace(std::move(*pre));
  if (!config.classifier_dir.empty()) {
    ClassifierOptions co = config.classifier;
    co.pool = p.pool_.get();
    co.isa = p.isa_;
    co.placement = config.placement;
    co.max_frame_width = config.max_frame_width;
    co.max_frame_height = config.max_frame_height;
    auto c = Classifier::configure(config.classifier_dir, co);
    if (!c) return runtime::make_error(c.error().code, tag + std::string(": ") + c.error().message);
    p.classifier_ = std::move(*c);
  }
  return p;
}

Detections Pipeline::make_detections() const {
  Detections d;
  d.boxes.resize(static_cast<std::size_t>(config_.max_detections));
  if (classifier_) d.classes.resize(static_cast<std::size_t>(config_.max_detections));
  return d;
}

ProcessStatus Pipeline::process(const FrameView& frame, Detections& out) noexcept {
  using clock = std::chrono::steady_clock;
  auto ms = [](clock::time_point a, clock::time_point b) {
    return std::chrono::duration<float, std::milli>(b - a).count();
  };
  out.count = 0;
  out.classified = 0;
  out.times = StageTimes{};
  if (out.boxes.size() < static_cast<std::size_t>(config_.max_detections) ||
      (classifier_ && out.classes.size() < static_cast<std::size_t>(config_.max_detections))) {
    return ProcessStatus::kSmallOutput;
  }
  const auto t0 = clock::now();
  if (!pre_->run(frame, map_in_.data())) return ProcessStatus::kBadFrame;
  const auto t1 = clock::now();
  shifts_->run(*model_, map_in_.data());
  const auto t2 = clock::now();
  const int n = localizer_->run(shifts_->output(), map_in_.data(), frame.width, frame.height,
                                out.boxes.data());
  const auto t3 = clock::now();
  out.frame_width = frame.width;
  out.frame_height = frame.height;
  out.count = n < 0 ? 0 : n;
  auto t4 = t3;
  if (classifier_) {
    ClassifyTimes ct;
    const int m =
        classifier_->classify(frame, out.boxes.data(), out.count, out.classes.data(), &ct);
    out.classified = m < 0 ? 0 : m;
    for (int i = out.classified; i < out.count; ++i) {
      CropClass& c = out.classes[static_cast<std::size_t>(i)];
      c.count = 0;
      c.top[0] = NounResult{};
    }
    out.times.crops_ms = ct.crops_ms;
    out.times.tower_ms = ct.tower_ms;
    out.times.decoder_ms = ct.decoder_ms;
    t4 = clock::now();
  }
  out.times.preprocess_ms = ms(t0, t1);
  out.times.mae_ms = ms(t1, t2);
  out.times.localize_ms = ms(t2, t3);
  out.times.total_ms = ms(t0, t4);
  return ProcessStatus::kOk;
}

}  // namespace anomnovic::component
