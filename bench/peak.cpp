// peak.cpp: see peak.hpp. The loops are inline asm so that the compiler cannot add, remove
// or reorder work: 12 independent vfmadd231ps chains (enough to cover 4-cycle latency on
// 2 FMA pipes), unrolled 4 times per iteration.
#include "peak.hpp"

#include <immintrin.h>
#include <pthread.h>
#include <sched.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <thread>
#include <vector>

#include "anomnovic/kernels/cpu_features.hpp"

namespace anomnovic::bench {
namespace {

using Clock = std::chrono::steady_clock;

constexpr int kChains = 12;
constexpr int kUnroll = 4;

#define ANOMNOVIC_FMA12(ACC)                                                \
  "vfmadd231ps %[x], %[y], %[" #ACC "0]\n\tvfmadd231ps %[x], %[y], %[" #ACC \
  "1]\n\t"                                                                  \
  "vfmadd231ps %[x], %[y], %[" #ACC "2]\n\tvfmadd231ps %[x], %[y], %[" #ACC \
  "3]\n\t"                                                                  \
  "vfmadd231ps %[x], %[y], %[" #ACC "4]\n\tvfmadd231ps %[x], %[y], %[" #ACC \
  "5]\n\t"                                                                  \
  "vfmadd231ps %[x], %[y], %[" #ACC "6]\n\tvfmadd231ps %[x], %[y], %[" #ACC \
  "7]\n\t"                                                                  \
  "vfmadd231ps %[x], %[y], %[" #ACC "8]\n\tvfmadd231ps %[x], %[y], %[" #ACC \
  "9]\n\t"                                                                  \
  "vfmadd231ps %[x], %[y], %[" #ACC "10]\n\tvfmadd231ps %[x], %[y], %[" #ACC "11]\n\t"

#define ANOMNOVIC_FMA_OPERANDS(CONSTRAINT)                                        \
  : [c0] "+" CONSTRAINT(c0), [c1] "+" CONSTRAINT(c1), [c2] "+" CONSTRAINT(c2),            \
    [c3] "+" CONSTRAINT(c3), [c4] "+" CONSTRAINT(c4), [c5] "+" CONSTRAINT(c5),            \
    [c6] "+" CONSTRAINT(c6), [c7] "+" CONSTRAINT(c7), [c8] "+" CONSTRAINT(c8),            \
    [c9] "+" CONSTRAINT(c9), [c10] "+" CONSTRAINT(c10), [c11] "+" CONSTRAINT(c11)         \
  : [x] CONSTRAINT(x), [y] CONSTRAINT(y)

// Returns a value derived from the accumulators so the work is observable.
__attribute__((target("avx512f"), noinline)) float fma_loop_zmm(long iters) {
  // Separate variables, not an array: an array would be stored and reloaded around the asm.
  __m512 c0 = _mm512_setzero_ps(), c1 = c0, c2 = c0, c3 = c0, c4 = c0, c5 = c0, c6 = c0, c7 = c0,
         c8 = c0, c9 = c0, c10 = c0, c11 = c0;
  const __m512 x = _mm512_set1_ps(0.999999f);
  const __m512 y = _mm512_set1_ps(1e-7f);
  for (long i = 0; i < iters; ++i) {
    asm volatile(ANOMNOVIC_FMA12(c) ANOMNOVIC_FMA12(c) ANOMNOVIC_FMA12(c) ANOMNOVIC_FMA12(c)
                     ANOMNOVIC_FMA_OPERANDS("v"));
  }
  const __m512 s =
      _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(_mm512_add_ps(c0, c1), _mm512_add_ps(c2, c3)),
                                  _mm512_add_ps(_mm512_add_ps(c4, c5), _mm512_add_ps(c6, c7))),
                    _mm512_add_ps(_mm512_add_ps(c8, c9), _mm512_add_ps(c10, c11)));
  return _mm512_reduce_add_ps(s);
}

__attribute__((target("avx2,fma"), noinline)) float fma_loop_ymm(long iters) {
  __m256 c0 = _mm256_setzero_ps(), c1 = c0, c2 = c0, c3 = c0, c4 = c0, c5 = c0, c6 = c0, c7 = c0,
         c8 = c0, c9 = c0, c10 = c0, c11 = c0;
  const __m256 x = _mm256_set1_ps(0.999999f);
  const __m256 y = _mm256_set1_ps(1e-7f);
  for (long i = 0; i < iters; ++i) {
    asm volatile(ANOMNOVIC_FMA12(c) ANOMNOVIC_FMA12(c) ANOMNOVIC_FMA12(c) ANOMNOVIC_FMA12(c)
                     ANOMNOVIC_FMA_OPERANDS("x"));
  }
  const __m256 s =
      _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(_mm256_add_ps(c0, c1), _mm256_add_ps(c2, c3)),
                                  _mm256_add_ps(_mm256_add_ps(c4, c5), _mm256_add_ps(c6, c7))),
                    _mm256_add_ps(_mm256_add_ps(c8, c9), _mm256_add_ps(c10, c11)));
  alignas(32) float out[8];
  _mm256_store_ps(out, s);
  return out[0] + out[7];
}

#undef ANOMNOVIC_FMA12
#undef ANOMNOVIC_FMA_OPERANDS

void pin_to_cpu(int cpu) {
  cpu_set_t set;
  CPU_ZERO(&set);
  CPU_SET(cpu, &set);
  pthread_setaffinity_np(pthread_self(), sizeof(set), &set);
}

volatile float g_sink = 0.0f;

float run_loop(bool zmm, long iters) { return zmm ? fma_loop_zmm(iters) : fma_loop_ymm(iters); }

}  // namespace

bool fma_peak_uses_avx512() { return kernels::cpu_features().avx512f; }

double measure_fma_peak_gflops(int threads, double seconds) {
  threads = std::max(1, threads);
  const bool zmm = fma_peak_uses_avx512();
  const double flop_per_iter = 2.0 * kChains * kUnroll * (zmm ? 16 : 8);

  // Calibrate one trial to ~20 ms on the calling thread.
  long iters = 1 << 12;
  for (;;) {
    const auto t0 = Clock::now();
    g_sink = run_loop(zmm, iters);
    const double s = std::chrono::duration<double>(Clock::now() - t0).count();
    if (s > 0.005) {
      iters = std::max(1L, static_cast<long>(static_cast<double>(iters) * 0.02 / s));
      break;
    }
    iters *= 4;
  }
  const int trials = std::max(3, static_cast<int>(seconds / 0.02));

  std::vector<double> gflops;
  for (int t = 0; t < trials; ++t) {
    std::atomic<int> ready{0};
    std::atomic<bool> go{false};
    std::vector<double> secs(threads, 0.0);
    std::vector<std::thread> pool;
    for (int w = 0; w < threads; ++w) {
      pool.emplace_back([&, w] {
        pin_to_cpu(w);
        g_sink = run_loop(zmm, iters / 64 + 1);  // warm up the vector unit
        ready.fetch_add(1);
        while (!go.load(std::memory_order_acquire)) {
        }
        const auto t0 = Clock::now();
        g_sink = run_loop(zmm, iters);
        secs[w] = std::chrono::duration<double>(Clock::now() - t0).count();
      });
    }
    while (ready.load() < threads) {
    }
    go.store(true, std::memory_order_release);
    for (auto& th : pool) th.join();
    const double slowest = *std::max_element(secs.begin(), secs.end());
    gflops.push_back(flop_per_iter * static_cast<double>(iters) * threads / slowest / 1e9);
  }
  std::sort(gflops.begin(), gflops.end());
  return gflops[gflops.size() / 2];
}

}  // namespace anomnovic::bench
