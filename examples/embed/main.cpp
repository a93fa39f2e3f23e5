// anomnovic_embed MODEL_DIR IMAGE [THREADS]: the frame pipeline embedded without DDS. Configures
// a Pipeline from an MAE model directory (with the model's localize.json thresholds if it has
// one, as `anomnovic detect` does), runs one image file through it and prints the boxes:
//   IMAGE: W x H, N boxes (preprocess P ms, mae M ms, localize L ms)
//   box X Y W H SCORE        (frame pixels, top-left corner and size; best score first)
// Exit 0 on success, 1 on a model, image or processing error, 2 on bad arguments.
#include <cstdio>
#include <cstdlib>
#include <string>

#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/component/pipeline.hpp"

namespace ac = anomnovic::component;

int main(int argc, char** argv) {
  if (argc < 3 || argc > 4) {
    std::fprintf(stderr, "usage: %s MODEL_DIR IMAGE [THREADS]\n", argv[0]);
    return 2;
  }
  ac::PipelineConfig cfg;
  cfg.model_dir = argv[1];
  cfg.max_detections = 100;
  if (argc == 4) {
    char* end = nullptr;
    const long t = std::strtol(argv[3], &end, 10);
    if (end == argv[3] || *end != '\0' || t < 1 || t > 256) {
      std::fprintf(stderr, "THREADS: expected an integer in [1, 256], got '%s'\n", argv[3]);
      return 2;
    }
    cfg.threads = static_cast<int>(t);
  }
  auto localize = ac::model_localize_config(cfg.model_dir);
  if (!localize) {
    std::fprintf(stderr, "%s\n", localize.error().message.c_str());
    return 1;
  }
  cfg.localize = *localize;
  auto image = ac::read_rgb(argv[2]);
  if (!image) {
    std::fprintf(stderr, "%s\n", image.error().message.c_str());
    return 1;
  }
  cfg.max_frame_width = image->width;
  cfg.max_frame_height = image->height;

  auto pipeline = ac::Pipeline::configure(cfg);  // loads, plans and sizes everything
  if (!pipeline) {
    std::fprintf(stderr, "%s\n", pipeline.error().message.c_str());
    return 1;
  }
  ac::Detections dets = pipeline->make_detections();
  const ac::FrameView frame{image->width, image->height, ac::PixelFormat::kRgb8,
                            static_cast<std::size_t>(image->width) * 3, image->pixels.data()};
  const ac::ProcessStatus status = pipeline->process(frame, dets);  // no heap calls
  if (status != ac::ProcessStatus::kOk) {
    std::fprintf(stderr, "%s: process: %s\n", argv[2], ac::to_string(status));
    return 1;
  }
  std::printf("%s: %d x %d, %d boxes (preprocess %.2f ms, mae %.2f ms, localize %.2f ms)\n",
              argv[2], dets.frame_width, dets.frame_height, dets.count, dets.times.preprocess_ms,
              dets.times.mae_ms, dets.times.localize_ms);
  for (int i = 0; i < dets.count; ++i) {
    const auto& b = dets.boxes[static_cast<std::size_t>(i)];
    std::printf("box %.9g %.9g %.9g %.9g %.9g\n", b.x, b.y, b.w, b.h, b.score);
  }
  return 0;
}
