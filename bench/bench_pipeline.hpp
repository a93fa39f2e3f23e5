// bench_pipeline.hpp: `anomnovic bench pipeline`: the whole frame pipeline in-process (no DDS).
#pragma once

namespace anomnovic::bench {

// Exit status: 0 ok; 1 run-time failure (model, frames, output files); 2 bad command line or
// config; 3 --fail-over-budget and the total p99 is above the latency budget.
int bench_pipeline_main(int argc, char** argv);

}  // namespace anomnovic::bench
