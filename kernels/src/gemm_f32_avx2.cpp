// gemm_f32_avx2.cpp: f32 GEMM, AVX2 + FMA, micro-tile 6 x 16 (12 ymm accumulators).
//
// Layouts
// - Packed B: column panels of kNr = 16 columns; panel p holds B[kk, 16p .. 16p + 15] for
//   kk = 0..k-1, contiguous ([k][16]); the last panel is zero-padded to 16 columns.
// - Scratch (per call): packed A for the tile's rows and one K block, in blocks of kMr = 6 rows,
// each block
//   [kc][6] (row r of the block at offset r); then a partial-sum buffer for one column chunk.
//
// Loops (one call = one tile [m0, m1) x [n0, n1)):
//   for each chunk of kNc columns -> for each K block of kKc: pack A [m0, m1) x K block
//     -> for each 16-column panel (B micro-panel kKc x 16 = 32 KiB stays in L1)
//       -> for each 6-row block: micro-kernel.
//   Between K blocks the accumulators go to the partial buffer in scratch (never to c, so a
//   residual that aliases c is read intact at the last K block).
//
// Determinism: every output element is one FMA chain acc = fma(a[kk], b[kk], acc), kk = 0..k-1
// in order, starting from +0, whatever the tile bounds or its position in a micro-tile
// (partial row blocks use a kernel instantiated for fewer rows; partial column panels compute
// on the zero padding and store with a mask). Then v = act(acc + bias) + residual.
// GCC 12 reports false -Wmaybe-uninitialized inside its AVX-512 intrinsic headers
// (_mm512_undefined_ps in min/max/roundscale/scalef) once they are inlined here.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#include <immintrin.h>

#include <algorithm>
#include <cassert>
#include <cstddef>
#include <cstdint>

#include "kernels_internal.hpp"
#include "simd_math_avx2.hpp"

namespace anomnovic::kernels::avx2 {

const int kGemmMr = 6;
const int kGemmNr = 16;
const int kGemmTileM = 72;
const int kGemmTileN = 384;

namespace {

constexpr int kMr = 6;
constexpr int kNr = 16;
constexpr int kKc = 512;  // K block: a B micro-panel is kKc * 16 * 4 B = 32 KiB (L1 is 48 KiB)
constexpr int kNc = 384;  // column chunk covered by the partial-sum buffer (>= kGemmTileN)

inline int round_up(int x, int m) { return (x + m - 1) / m * m; }

// Pack rows [r0, r0 + rows) of A (rows <= kMr) into dst[k][kMr].
void pack_a_block(const float* a, std::ptrdiff_t lda, int rows, int k, float* dst) {
  int r = 0;
  for (; r + 4 <= rows; r += 4) {
    const float* s0 = a + r * lda;
    const float* s1 = s0 + lda;
    const float* s2 = s1 + lda;
    const float* s3 = s2 + lda;
    int kk = 0;
    for (; kk + 4 <= k; kk += 4) {
      __m128 v0 = _mm_loadu_ps(s0 + kk);
      __m128 v1 = _mm_loadu_ps(s1 + kk);
      __m128 v2 = _mm_loadu_ps(s2 + kk);
      __m128 v3 = _mm_loadu_ps(s3 + kk);
      _MM_TRANSPOSE4_PS(v0, v1, v2, v3);
      _mm_storeu_ps(dst + (kk + 0) * kMr + r, v0);
      _mm_storeu_ps(dst + (kk + 1) * kMr + r, v1);
      _mm_storeu_ps(dst + (kk + 2) * kMr + r, v2);
      _mm_storeu_ps(dst + (kk + 3) * kMr + r, v3);
    }
    for (; kk < k; ++kk) {
      dst[kk * kMr + r + 0] = s0[kk];
      dst[kk * kMr + r + 1] = s1[kk];
      dst[kk * kMr + r + 2] = s2[kk];
      dst[kk * kMr + r + 3] = s3[kk];
    }
  }
  for (; r < rows; ++r) {
    const float* s = a + r * lda;
    for (int kk = 0; kk < k; ++kk) dst[kk * kMr + r] = s[kk];
  }
}

struct Epilogue {
  const GemmParams* p;
  int row;  // first output row of the micro-tile
  int col;  // first output column of the micro-tile
  __m256i mask0, mask1;
  bool full;  // all 16 columns valid
};

template <int R>
inline void store_c(const Epilogue& e, __m256 (&acc)[kMr][2]) {
  const GemmParams& p = *e.p;
  __m256 bias0 = _mm256_setzero_ps();
  __m256 bias1 = _mm256_setzero_ps();
  if (p.bias != nullptr) {
    bias0 = _mm256_maskload_ps(p.bias + e.col, e.mask0);
    bias1 = _mm256_maskload_ps(p.bias + e.col + 8, e.mask1);
  }
#pragma GCC unroll 6
  for (int r = 0; r < R; ++r) {
    __m256 v0 = acc[r][0];
    __m256 v1 = acc[r][1];
    if (p.bias != nullptr) {
      v0 = _mm256_add_ps(v0, bias0);
      v1 = _mm256_add_ps(v1, bias1);
    }
    v0 = activation_ps(v0, p.act);
    v1 = activation_ps(v1, p.act);
    const std::ptrdiff_t i = e.row + r;
    float* c = p.c + i * p.ldc + e.col;
    if (e.full) {
      if (p.residual != nullptr) {
        const float* res = p.residual + i * p.ldr + e.col;
        v0 = _mm256_add_ps(v0, _mm256_loadu_ps(res));
        v1 = _mm256_add_ps(v1, _mm256_loadu_ps(res + 8));
      }
      _mm256_storeu_ps(c, v0);
      _mm256_storeu_ps(c + 8, v1);
    } else {
      if (p.residual != nullptr) {
        const float* res = p.residual + i * p.ldr + e.col;
        v0 = _mm256_add_ps(v0, _mm256_maskload_ps(res, e.mask0));
        v1 = _mm256_add_ps(v1, _mm256_maskload_ps(res + 8, e.mask1));
      }
      _mm256_maskstore_ps(c, e.mask0, v0);
      _mm256_maskstore_ps(c + 8, e.mask1, v1);
    }
  }
}

// R rows x 16 columns over kc steps. ap: [kc][kMr], bp: [kc][16]. part: R x 16 partial sums.
// b_next: the next B micro-panel (same K block), prefetched into L2 while this one runs.
template <int R>
void micro_kernel(const float* ap, const float* bp, const float* b_next, int kc, float* part,
                  bool first, bool last, const Epilogue& e) {
  __m256 acc[kMr][2];
#pragma GCC unroll 6
  for (int r = 0; r < R; ++r) {
    if (first) {
      acc[r][0] = _mm256_setzero_ps();
      acc[r][1] = _mm256_setzero_ps();
    } else {
      acc[r][0] = _mm256_load_ps(part + r * kNr);
      acc[r][1] = _mm256_load_ps(part + r * kNr + 8);
    }
  }
#pragma GCC unroll 2
  for (int kk = 0; kk < kc; ++kk) {
    const __m256 b0 = _mm256_loadu_ps(bp);
    const __m256 b1 = _mm256_loadu_ps(bp + 8);
    _mm_prefetch(reinterpret_cast<const char*>(ap + 8 * kMr), _MM_HINT_T0);
    _mm_prefetch(reinterpret_cast<const char*>(b_next), _MM_HINT_T1);
    _mm_prefetch(reinterpret_cast<const char*>(b_next + 16), _MM_HINT_T1);
    b_next += kNr;
#pragma GCC unroll 6
    for (int r = 0; r < R; ++r) {
      const __m256 av = _mm256_set1_ps(ap[r]);
      acc[r][0] = _mm256_fmadd_ps(av, b0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(av, b1, acc[r][1]);
    }
    ap += kMr;
    bp += kNr;
  }
  if (last) {
    store_c<R>(e, acc);
  } else {
#pragma GCC unroll 6
    for (int r = 0; r < R; ++r) {
      _mm256_store_ps(part + r * kNr, acc[r][0]);
      _mm256_store_ps(part + r * kNr + 8, acc[r][1]);
    }
  }
}

using MicroKernel = void (*)(const float*, const float*, const float*, int, float*, bool, bool,
                             const Epilogue&);
constexpr MicroKernel kMicroKernels[kMr + 1] = {
    nullptr,         micro_kernel<1>, micro_kernel<2>, micro_kernel<3>,
    micro_kernel<4>, micro_kernel<5>, micro_kernel<6>,
};

// Lanes [0, count) set (count clamped to [0, 8]).
inline __m256i lane_mask(int count) {
  const __m256i idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(std::clamp(count, 0, 8)), idx);
}

}  // namespace

std::size_t gemm_packed_floats(int n, int k) {
  return static_cast<std::size_t>(round_up(n, kNr)) * static_cast<std::size_t>(k);
}

void gemm_pack_nt(const float* w, int n, int k, std::ptrdiff_t ldw, float* packed) {
  assert(n >= 0 && k >= 0 && ldw >= k);
  const int panels = round_up(n, kNr) / kNr;
  for (int pi = 0; pi < panels; ++pi) {
    float* dst = packed + static_cast<std::ptrdiff_t>(pi) * k * kNr;
    for (int j = 0; j < kNr; ++j) {
      const int col = pi * kNr + j;
      if (col < n) {
        const float* src = w + col * ldw;
        for (int kk = 0; kk < k; ++kk) dst[kk * kNr + j] = src[kk];
      } else {
        for (int kk = 0; kk < k; ++kk) dst[kk * kNr + j] = 0.0f;
      }
    }
  }
}

void gemm_pack_nn(const float* b, int k, int n, std::ptrdiff_t ldb, float* packed) {
  assert(n >= 0 && k >= 0 && ldb >= n);
  const int panels = round_up(n, kNr) / kNr;
  for (int pi = 0; pi < panels; ++pi) {
    float* dst = packed + static_cast<std::ptrdiff_t>(pi) * k * kNr;
    const int cols = std::min(kNr, n - pi * kNr);
    for (int kk = 0; kk < k; ++kk) {
      const float* src = b + kk * ldb + pi * kNr;
      for (int j = 0; j < kNr; ++j) dst[kk * kNr + j] = j < cols ? src[j] : 0.0f;
    }
  }
}

std::size_t gemm_scratch_floats(int tile_m, int k) {
  const std::size_t rows = static_cast<std::size_t>(round_up(std::max(tile_m, 1), kMr));
  // packed A for one K block (rounded to 16 floats to keep the partials 64-byte aligned),
  // then the partial sums of one column chunk
  const std::size_t a_floats = (rows * static_cast<std::size_t>(std::min(k, kKc)) + 15) / 16 * 16;
  return a_floats + rows * kNc;
}

// Packed A (all rows, all K): K block kb (columns pc = kb * kKc ..) starts at
// round_up(m, kMr) * pc; inside it, row block b is [kc][kMr] at b * kMr * kc (kc = that block's
// width), exactly what gemm() packs per call into scratch.
std::size_t gemm_packed_a_floats(int m, int k) {
  return static_cast<std::size_t>(round_up(std::max(m, 1), kMr)) * static_cast<std::size_t>(k);
}

void gemm_pack_a(const float* a, std::ptrdiff_t lda, int m, int k, int block0, int block1,
                 float* packed) {
  const std::ptrdiff_t rows_padded = round_up(std::max(m, 1), kMr);
  for (int pc = 0; pc < k; pc += kKc) {
    const int kc = std::min(kKc, k - pc);
    for (int b = block0; b < block1; ++b) {
      const int r0 = b * kMr;
      pack_a_block(a + r0 * lda + pc, lda, std::min(kMr, m - r0), kc,
                   packed + rows_padded * pc + static_cast<std::ptrdiff_t>(b) * kMr * kc);
    }
  }
}

void gemm(const GemmParams& p, int m0, int m1, int n0, int n1, float* scratch) {
  assert(0 <= m0 && m0 <= m1 && m1 <= p.m && 0 <= n0 && n0 <= n1 && n1 <= p.n);
  assert(n0 % kNr == 0 && (n1 % kNr == 0 || n1 == p.n));
  assert((p.packed_a != nullptr || p.lda >= p.k) && p.ldc >= p.n &&
         (p.residual == nullptr || p.ldr >= p.n));
  assert(p.packed_a == nullptr || m0 % kMr == 0);
  assert(reinterpret_cast<std::uintptr_t>(scratch) % 64 == 0);
  const int rows = m1 - m0;
  if (rows <= 0 || n1 <= n0) return;
  const int k = p.k;
  const int blocks = (rows + kMr - 1) / kMr;
  float* packed_a = scratch;
  float* part =
      scratch + (static_cast<std::size_t>(blocks) * kMr * std::min(k, kKc) + 15) / 16 * 16;

  Epilogue e{&p, 0, 0, lane_mask(8), lane_mask(8), true};
  for (int jc = n0; jc < n1; jc += kNc) {
    const int jc_end = std::min(n1, jc + kNc);
    // k == 0: one empty "block" so that the epilogue still runs.
    for (int pc = 0; pc < std::max(k, 1); pc += kKc) {
      const int kc = std::min(kKc, k - pc);
      const bool first = pc == 0;
      const bool last = pc + kKc >= k;
      // This K block's A row blocks: pre-packed by the caller, or packed here.
      const float* a_blocks = packed_a;
      if (p.packed_a != nullptr) {
        a_blocks = p.packed_a + static_cast<std::ptrdiff_t>(round_up(p.m, kMr)) * pc +
                   static_cast<std::ptrdiff_t>(m0 / kMr) * kMr * kc;
      } else {
        for (int b = 0; b < blocks; ++b) {
          const int r0 = m0 + b * kMr;
          pack_a_block(p.a + r0 * p.lda + pc, p.lda, std::min(kMr, m1 - r0), kc,
                       packed_a + static_cast<std::ptrdiff_t>(b) * kMr * kc);
        }
      }
      for (int jr = jc; jr < jc_end; jr += kNr) {
        const float* bp = p.packed_b + static_cast<std::ptrdiff_t>(jr / kNr) * k * kNr +
                          static_cast<std::ptrdiff_t>(pc) * kNr;
        const int cols = std::min(kNr, jc_end - jr);
        // the next panel of this chunk (or this one again at the chunk's end)
        const float* b_next = jr + kNr < jc_end ? bp + static_cast<std::ptrdiff_t>(k) * kNr : bp;
        e.col = jr;
        e.mask0 = lane_mask(cols);
        e.mask1 = lane_mask(cols - 8);
        e.full = cols == kNr;
        float* part_panel =
            part + static_cast<std::ptrdiff_t>((jr - jc) / kNr) * blocks * kMr * kNr;
        for (int b = 0; b < blocks; ++b) {
          const int r = std::min(kMr, rows - b * kMr);
          e.row = m0 + b * kMr;
          const float* ap = a_blocks + static_cast<std::ptrdiff_t>(b) * kMr * kc;
          kMicroKernels[r](ap, bp, b_next, kc, part_panel + b * kMr * kNr, first, last, e);
        }
      }
    }
  }
}

}  // namespace anomnovic::kernels::avx2
