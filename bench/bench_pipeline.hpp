// bench_pipeline.hpp: `anomnovic bench pipeline`: the whole frame pipeline in-process (no DDS).
#pragma once

#include <string>
#include <vector>

#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "anomnovic/runtime/status.hpp"
#include "stats.hpp"

namespace anomnovic::bench {

// Exit status: 0 ok; 1 run-time failure (model, frames, output files); 2 bad command line or
// config; 3 --fail-over-budget and the total p99 is above the latency budget.
int bench_pipeline_main(int argc, char** argv);

// Processing time per frame, ours (Pipeline::process) vs bench pipeline's libtorch baseline
// (OpenCV resize + torch normalise, TorchMae, our localizer; with a classifier our Cropper on our
// boxes, the torch_clip tower, the libtorch beam search), over `count` frames (cycled) after
// `warmup` frames each, alternating blocks of `block` frames between the engines.
struct ProcessingComparison {
  bool available = false;  // the libtorch baseline ran; else `note` says why
  std::string note;
  Summary ours, libtorch;  // ms per frame
  int frames = 0;
};
runtime::Expected<ProcessingComparison> compare_processing(
    const component::PipelineConfig& pc, const std::vector<component::RgbImage>& frames, int count,
    int warmup, int block);

}  // namespace anomnovic::bench
