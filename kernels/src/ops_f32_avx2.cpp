// ops_f32_avx2.cpp: layer norm, softmax, activations and add, AVX2 + FMA (8 floats a vector).
//
// Numerics: the same algorithms as ops_f32_avx512.cpp (see there): Cephes exp for softmax
// (~1 ulp, exactly 0 below -87.34), GELU / QuickGELU from simd_math_avx2.hpp (shared with the
// GEMM epilogue), corrected two-pass layer norm, per-lane f32 row reductions in a fixed order
// followed by a fixed horizontal reduction.
#include <immintrin.h>

#include <algorithm>
#include <cassert>
#include <cmath>
#include <cstddef>

#include "kernels_internal.hpp"
#include "simd_math_avx2.hpp"

namespace anomnovic::kernels::avx2 {
namespace {

constexpr int kW = 8;

// Lanes [0, rem) set, rem in [0, 8].
inline __m256i tail_mask(int rem) {
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(rem), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

inline float hsum(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}

inline float hmax(__m256 v) {
  __m128 s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_max_ps(s, _mm_movehl_ps(s, s));
  s = _mm_max_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}

// exp(x) for softmax, ~1 ulp; exactly 0 for x < -87.34 (so masked -inf scores give 0); NaN
// propagates.
inline __m256 softmax_exp_ps(__m256 x) {
  const __m256 lo = _mm256_set1_ps(-87.33654f);
  const __m256 hi = _mm256_set1_ps(88.02969f);
  const __m256 under = _mm256_cmp_ps(x, lo, _CMP_LT_OQ);
  x = _mm256_max_ps(lo, _mm256_min_ps(hi, x));  // operand order keeps NaN
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 p = _mm256_set1_ps(1.9875691500e-4f);
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.3981999507e-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.3334519073e-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.1665795894e-2f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.6666665459e-1f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.0000001201e-1f));
  __m256 y = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), r);
  y = _mm256_add_ps(y, _mm256_set1_ps(1.0f));
  const __m256i e =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  y = _mm256_mul_ps(y, _mm256_castsi256_ps(e));
  return _mm256_andnot_ps(under, y);
}

template <typename F>
inline void map_inplace(float* x, std::size_t n, F f) {
  std::size_t i = 0;
  for (; i + kW <= n; i += kW) _mm256_storeu_ps(x + i, f(_mm256_loadu_ps(x + i)));
  if (i < n) {
    const __m256i m = tail_mask(static_cast<int>(n - i));
    _mm256_maskstore_ps(x + i, m, f(_mm256_maskload_ps(x + i, m)));
  }
}

}  // namespace

void layer_norm(const float* x, std::ptrdiff_t ldx, float* y, std::ptrdiff_t ldy, int rows,
                int cols, const float* gamma, const float* beta, float eps) {
  assert(rows >= 0 && cols > 0 && ldx >= cols && ldy >= cols && gamma != nullptr);
  const int full = cols / kW * kW;
  const bool has_tail = full < cols;
  const __m256i m = tail_mask(cols - full);
  const __m256 mf = _mm256_castsi256_ps(m);
  for (int r = 0; r < rows; ++r) {
    const float* xr = x + r * ldx;
    float* yr = y + r * ldy;
    __m256 s0 = _mm256_setzero_ps(), s1 = _mm256_setzero_ps();
    int c = 0;
    for (; c + 2 * kW <= full; c += 2 * kW) {
      s0 = _mm256_add_ps(s0, _mm256_loadu_ps(xr + c));
      s1 = _mm256_add_ps(s1, _mm256_loadu_ps(xr + c + kW));
    }
    if (c < full) s0 = _mm256_add_ps(s0, _mm256_loadu_ps(xr + c));
    if (has_tail) s1 = _mm256_add_ps(s1, _mm256_maskload_ps(xr + full, m));
    const float mean = hsum(_mm256_add_ps(s0, s1)) / static_cast<float>(cols);
    const __m256 vmean = _mm256_set1_ps(mean);
    // Corrected two-pass: d = x - mean is exact near the mean (Sterbenz), sum(d) fixes the
    // rounding of the f32 mean, sum(d^2) - sum(d)^2 / n is the variance.
    s0 = _mm256_setzero_ps();
    s1 = _mm256_setzero_ps();
    __m256 q0 = _mm256_setzero_ps(), q1 = _mm256_setzero_ps();
    for (c = 0; c + 2 * kW <= full; c += 2 * kW) {
      const __m256 d0 = _mm256_sub_ps(_mm256_loadu_ps(xr + c), vmean);
      const __m256 d1 = _mm256_sub_ps(_mm256_loadu_ps(xr + c + kW), vmean);
      s0 = _mm256_add_ps(s0, d0);
      s1 = _mm256_add_ps(s1, d1);
      q0 = _mm256_fmadd_ps(d0, d0, q0);
      q1 = _mm256_fmadd_ps(d1, d1, q1);
    }
    if (c < full) {
      const __m256 d0 = _mm256_sub_ps(_mm256_loadu_ps(xr + c), vmean);
      s0 = _mm256_add_ps(s0, d0);
      q0 = _mm256_fmadd_ps(d0, d0, q0);
    }
    if (has_tail) {
      const __m256 d1 = _mm256_and_ps(mf, _mm256_sub_ps(_mm256_maskload_ps(xr + full, m), vmean));
      s1 = _mm256_add_ps(s1, d1);
      q1 = _mm256_fmadd_ps(d1, d1, q1);
    }
    const double sum_d = static_cast<double>(hsum(_mm256_add_ps(s0, s1)));
    const double sum_d2 = static_cast<double>(hsum(_mm256_add_ps(q0, q1)));
    const double corr = sum_d / cols;
    const double var = std::max(sum_d2 / cols - corr * corr, 0.0);
    const __m256 vcorr = _mm256_set1_ps(static_cast<float>(corr));
    const __m256 vrstd =
        _mm256_set1_ps(static_cast<float>(1.0 / std::sqrt(var + static_cast<double>(eps))));
    for (c = 0; c < full; c += kW) {
      const __m256 d = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(xr + c), vmean), vcorr);
      const __m256 t = _mm256_mul_ps(d, vrstd);
      const __m256 g = _mm256_loadu_ps(gamma + c);
      _mm256_storeu_ps(yr + c, beta != nullptr ? _mm256_fmadd_ps(t, g, _mm256_loadu_ps(beta + c))
                                               : _mm256_mul_ps(t, g));
    }
    if (has_tail) {
      const __m256 d = _mm256_sub_ps(_mm256_sub_ps(_mm256_maskload_ps(xr + full, m), vmean), vcorr);
      const __m256 t = _mm256_mul_ps(d, vrstd);
      const __m256 g = _mm256_maskload_ps(gamma + full, m);
      _mm256_maskstore_ps(yr + full, m,
                          beta != nullptr
                              ? _mm256_fmadd_ps(t, g, _mm256_maskload_ps(beta + full, m))
                              : _mm256_mul_ps(t, g));
    }
  }
}

// A row whose entries are all -inf (fully masked) becomes all zeros (torch gives NaN).
void softmax_rows(float* x, std::ptrdiff_t ldx, int rows, int cols) {
  assert(rows >= 0 && cols > 0 && ldx >= cols);
  const int full = cols / kW * kW;
  const bool has_tail = full < cols;
  const __m256i m = tail_mask(cols - full);
  const __m256 mf = _mm256_castsi256_ps(m);
  const __m256 neg_inf = _mm256_set1_ps(-INFINITY);
  for (int r = 0; r < rows; ++r) {
    float* xr = x + r * ldx;
    __m256 vmax =
        has_tail ? _mm256_blendv_ps(neg_inf, _mm256_maskload_ps(xr + full, m), mf) : neg_inf;
    for (int c = 0; c < full; c += kW) vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(xr + c));
    const float max = hmax(vmax);
    if (max == -INFINITY) {
      for (int c = 0; c < cols; ++c) xr[c] = 0.0f;
      continue;
    }
    vmax = _mm256_set1_ps(max);
    __m256 s0 = _mm256_setzero_ps(), s1 = _mm256_setzero_ps();
    int c = 0;
    for (; c + 2 * kW <= full; c += 2 * kW) {
      const __m256 e0 = softmax_exp_ps(_mm256_sub_ps(_mm256_loadu_ps(xr + c), vmax));
      const __m256 e1 = softmax_exp_ps(_mm256_sub_ps(_mm256_loadu_ps(xr + c + kW), vmax));
      _mm256_storeu_ps(xr + c, e0);
      _mm256_storeu_ps(xr + c + kW, e1);
      s0 = _mm256_add_ps(s0, e0);
      s1 = _mm256_add_ps(s1, e1);
    }
    if (c < full) {
      const __m256 e0 = softmax_exp_ps(_mm256_sub_ps(_mm256_loadu_ps(xr + c), vmax));
      _mm256_storeu_ps(xr + c, e0);
      s0 = _mm256_add_ps(s0, e0);
    }
    if (has_tail) {
      const __m256 e1 =
          _mm256_and_ps(mf, softmax_exp_ps(_mm256_sub_ps(_mm256_maskload_ps(xr + full, m), vmax)));
      _mm256_maskstore_ps(xr + full, m, e1);
      s1 = _mm256_add_ps(s1, e1);
    }
    const __m256 inv = _mm256_set1_ps(1.0f / hsum(_mm256_add_ps(s0, s1)));
    for (c = 0; c < full; c += kW) {
      _mm256_storeu_ps(xr + c, _mm256_mul_ps(_mm256_loadu_ps(xr + c), inv));
    }
    if (has_tail) {
      _mm256_maskstore_ps(xr + full, m, _mm256_mul_ps(_mm256_maskload_ps(xr + full, m), inv));
    }
  }
}

void activation(float* x, std::size_t n, Activation act) {
  switch (act) {
    case Activation::kNone:
      return;
    case Activation::kGelu:
      map_inplace(x, n, gelu_ps);
      return;
    case Activation::kQuickGelu:
      map_inplace(x, n, quick_gelu_ps);
      return;
  }
}

void add(const float* x, const float* b, float* y, std::size_t n) {
  std::size_t i = 0;
  for (; i + kW <= n; i += kW) {
    _mm256_storeu_ps(y + i, _mm256_add_ps(_mm256_loadu_ps(x + i), _mm256_loadu_ps(b + i)));
  }
  if (i < n) {
    const __m256i m = tail_mask(static_cast<int>(n - i));
    _mm256_maskstore_ps(y + i, m,
                        _mm256_add_ps(_mm256_maskload_ps(x + i, m), _mm256_maskload_ps(b + i, m)));
  }
}

}  // namespace anomnovic::kernels::avx2
