// peak.hpp: the measured FP32 FMA peak of this machine, the yardstick for "% of peak".
//
// measure_fma_peak_gflops(threads, seconds): runs `threads` threads pinned to cpus
// 0..threads-1, each a loop of 12 independent FMA chains (inline asm, so exactly that and a
// loop counter): AVX-512 zmm if the CPU has AVX-512F, else AVX2 ymm (FMA3). It runs trials of
// ~20 ms for about `seconds` in total and returns the median trial's total GFLOP/s (1 FMA lane
// = 2 FLOP). The median, not the max, because the machine is shared and noisy (perf.md §1.2).
#pragma once

namespace anomnovic::bench {

double measure_fma_peak_gflops(int threads, double seconds);

// true when the loop above uses zmm (AVX-512), false for ymm (AVX2).
bool fma_peak_uses_avx512();

}  // namespace anomnovic::bench
