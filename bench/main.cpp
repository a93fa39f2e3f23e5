// anomnovic-bench: `anomnovic bench <what> [options]`.
#include <cstdio>
#include <cstring>

#include "bench_kernels.hpp"
#include "bench_mae.hpp"
#include "bench_tower.hpp"
#ifdef ANOMNOVIC_BENCH_DDS
#include "bench_dds.hpp"
#endif
#include "bench_pipeline.hpp"

int main(int argc, char** argv) {
  if (argc < 2 || std::strcmp(argv[1], "--help") == 0 || std::strcmp(argv[1], "-h") == 0) {
    std::printf(
        "usage: anomnovic bench <kernels|mae|pipeline|dds|tower> [options]   (--help after a name "
        "lists them)\n"
        "  kernels  GEMM GFLOP/s at the MAE's shapes vs the measured FMA peak, OpenBLAS, Eigen\n"
        "  mae      MAE forward latency (min/p50/p99) vs libtorch on the same weights\n"
        "  pipeline the frame pipeline in-process: per-stage latency, allocations, faults\n");
#ifdef ANOMNOVIC_BENCH_DDS
    std::printf(
        "  dds      end to end over loopback DDS with a separate play process: latency\n"
        "           histogram, nominal and overload, with/without pinning and SCHED_FIFO\n");
#endif
    std::printf("  tower    CLIP towers / NOVIC decoder per crop vs libtorch, same weights\n");
    return argc < 2 ? 2 : 0;
  }
#ifdef ANOMNOVIC_BENCH_DDS
  if (std::strcmp(argv[1], "dds") == 0) return anomnovic::bench::bench_dds_main(argc - 1, argv + 1);
#endif
  if (std::strcmp(argv[1], "kernels") == 0) return bench_kernels_main(argc - 1, argv + 1);
  if (std::strcmp(argv[1], "mae") == 0) return anomnovic::bench::bench_mae_main(argc - 1, argv + 1);
  if (std::strcmp(argv[1], "tower") == 0) {
    return anomnovic::bench::bench_tower_main(argc - 1, argv + 1);
  }
  if (std::strcmp(argv[1], "pipeline") == 0) {
    return anomnovic::bench::bench_pipeline_main(argc - 1, argv + 1);
  }
  std::fprintf(
      stderr,
      "anomnovic bench: unknown benchmark '%s' (expected kernels, mae, pipeline, dds or tower)\n",
      argv[1]);
  return 2;
}
