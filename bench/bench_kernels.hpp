// bench_kernels.hpp: `anomnovic-bench kernels`: f32 GEMM GFLOP/s at the MAE's shapes, ours (each
// ISA) next to OpenBLAS cblas_sgemm (NT, as nn.Linear) and Eigen, against the FMA peak
// measured in the same run.
//
// Options: --isa scalar,avx2,avx512|all (default: every supported SIMD ISA), --threads 1|2,
// --reps N, --shapes NAME,... (default all; --list-shapes prints them), --libs
// ours,openblas,eigen, --json FILE. Timing: 3 warm-up runs, then N runs; GFLOP/s from the
// median run (p50), "% peak" against measure_fma_peak_gflops(threads). For clean 2-thread
// peer numbers run one library per process (--libs openblas): OpenBLAS's worker threads spin
// after each call and starve other threads (perf.md §2.5).
// OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE in the environment force OpenBLAS's Haswell (AVX2)
// kernels; unset them for the AVX-512 baseline. The bench prints the core OpenBLAS picked.
#pragma once

// Global namespace: called from bench/main.cpp. argv[0] is the subcommand name.
int bench_kernels_main(int argc, char** argv);
