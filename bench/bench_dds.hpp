// bench_dds.hpp: `anomnovic bench dds` (bench/README.md): the DDS component end to end over
// loopback DDS. The bench process runs the DetectorNode and a Detection2DArray reader; a separate
// `anomnovic play` process publishes the frames, stamped with their publish time. Latency = the
// detection's receipt time - its source stamp (system clock, same host), in a fixed-bucket
// histogram (histogram.hpp). Phases: nominal rate and overload (2x the sustainable rate from a
// short calibration), each without and with CPU pinning + SCHED_FIFO.
#pragma once

namespace anomnovic::bench {

// Exit status: 0 done, 1 a run failed (no frame received, play failed, a DDS error), 2 bad
// options, 3 with --fail-over-budget when a nominal-phase p99 exceeds the budget.
int bench_dds_main(int argc, char** argv);

}  // namespace anomnovic::bench
