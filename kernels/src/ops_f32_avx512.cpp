// ops_f32_avx512.cpp: layer norm, softmax, activations and add, AVX-512F (16 floats a vector).
//
// Numerics (the same algorithms as ops_f32_avx2.cpp; element-wise results are identical,
// row reductions differ in width and so in rounding):
// - softmax exp: Cephes range reduction x = n ln2 + r (ln2 split in two), degree-5
//   polynomial, 2^n by exponent bits: ~1 ulp. Inputs are clamped to [-87.34, 88.03] so 2^n
//   stays a normal number; below -87.34 (including masked -inf) the result is exactly 0.
// - GELU / QuickGELU: gelu_ps / quick_gelu_ps of simd_math_avx512.hpp, the same functions
//   the GEMM epilogue uses, so a fused and an unfused activation agree bit for bit.
// - Layer norm: corrected two-pass (mean; then sum(x - mean) and sum((x - mean)^2)).
// - Row reductions accumulate per lane in f32 in a fixed order, then a fixed horizontal
//   reduction: a row's result depends only on that row.
//
// GCC 12's AVX-512 headers trip -Wmaybe-uninitialized on their own _mm512_undefined_*()
// placeholders once inlined (GCC bug 105593, fixed in GCC 13): a false positive.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#include <immintrin.h>

#include <algorithm>
#include <cassert>
#include <cmath>
#include <cstddef>

#include "kernels_internal.hpp"
#include "simd_math_avx512.hpp"

namespace anomnovic::kernels::avx512 {
namespace {

constexpr int kW = 16;

inline __mmask16 tail_mask(int rem) { return static_cast<__mmask16>((1u << rem) - 1u); }

// exp(x) for softmax, ~1 ulp; exactly 0 for x < -87.34 (so masked -inf scores give 0); NaN
// propagates.
inline __m512 softmax_exp_ps(__m512 x) {
  const __m512 lo = _mm512_set1_ps(-87.33654f);
  const __m512 hi = _mm512_set1_ps(88.02969f);
  const __mmask16 under = _mm512_cmp_ps_mask(x, lo, _CMP_LT_OQ);
  x = _mm512_max_ps(lo, _mm512_min_ps(hi, x));  // operand order keeps NaN
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.9875691500e-4f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.3981999507e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(8.3334519073e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.1665795894e-2f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.6666665459e-1f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(5.0000001201e-1f));
  __m512 y = _mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r);
  y = _mm512_add_ps(y, _mm512_set1_ps(1.0f));
  const __m512i e =
      _mm512_slli_epi32(_mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)), 23);
  y = _mm512_mul_ps(y, _mm512_castsi512_ps(e));
  return _mm512_mask_mov_ps(y, under, _mm512_setzero_ps());
}

template <typename F>
inline void map_inplace(float* x, std::size_t n, F f) {
  std::size_t i = 0;
  for (; i + kW <= n; i += kW) _mm512_storeu_ps(x + i, f(_mm512_loadu_ps(x + i)));
  if (i < n) {
    const __mmask16 m = tail_mask(static_cast<int>(n - i));
    _mm512_mask_storeu_ps(x + i, m, f(_mm512_maskz_loadu_ps(m, x + i)));
  }
}

}  // namespace

void layer_norm(const float* x, std::ptrdiff_t ldx, float* y, std::ptrdiff_t ldy, int rows,
                int cols, const float* gamma, const float* beta, float eps) {
  assert(rows >= 0 && cols > 0 && ldx >= cols && ldy >= cols && gamma != nullptr);
  const int full = cols / kW * kW;
  const __mmask16 m = tail_mask(cols - full);
  for (int r = 0; r < rows; ++r) {
    const float* xr = x + r * ldx;
    float* yr = y + r * ldy;
    __m512 s0 = _mm512_setzero_ps(), s1 = _mm512_setzero_ps();
    int c = 0;
    for (; c + 2 * kW <= full; c += 2 * kW) {
      s0 = _mm512_add_ps(s0, _mm512_loadu_ps(xr + c));
      s1 = _mm512_add_ps(s1, _mm512_loadu_ps(xr + c + kW));
    }
    if (c < full) s0 = _mm512_add_ps(s0, _mm512_loadu_ps(xr + c));
    if (m) s1 = _mm512_add_ps(s1, _mm512_maskz_loadu_ps(m, xr + full));
    const float mean = _mm512_reduce_add_ps(_mm512_add_ps(s0, s1)) / static_cast<float>(cols);
    const __m512 vmean = _mm512_set1_ps(mean);
    // Corrected two-pass: d = x - mean is exact near the mean (Sterbenz), sum(d) fixes the
    // rounding of the f32 mean, sum(d^2) - sum(d)^2 / n is the variance.
    s0 = _mm512_setzero_ps();
    s1 = _mm512_setzero_ps();
    __m512 q0 = _mm512_setzero_ps(), q1 = _mm512_setzero_ps();
    for (c = 0; c + 2 * kW <= full; c += 2 * kW) {
      const __m512 d0 = _mm512_sub_ps(_mm512_loadu_ps(xr + c), vmean);
      const __m512 d1 = _mm512_sub_ps(_mm512_loadu_ps(xr + c + kW), vmean);
      s0 = _mm512_add_ps(s0, d0);
      s1 = _mm512_add_ps(s1, d1);
      q0 = _mm512_fmadd_ps(d0, d0, q0);
      q1 = _mm512_fmadd_ps(d1, d1, q1);
    }
    if (c < full) {
      const __m512 d0 = _mm512_sub_ps(_mm512_loadu_ps(xr + c), vmean);
      s0 = _mm512_add_ps(s0, d0);
      q0 = _mm512_fmadd_ps(d0, d0, q0);
    }
    if (m) {
      const __m512 d1 = _mm512_maskz_sub_ps(m, _mm512_maskz_loadu_ps(m, xr + full), vmean);
      s1 = _mm512_add_ps(s1, d1);
      q1 = _mm512_fmadd_ps(d1, d1, q1);
    }
    const double sum_d = static_cast<double>(_mm512_reduce_add_ps(_mm512_add_ps(s0, s1)));
    const double sum_d2 = static_cast<double>(_mm512_reduce_add_ps(_mm512_add_ps(q0, q1)));
    const double corr = sum_d / cols;
    const double var = std::max(sum_d2 / cols - corr * corr, 0.0);
    const __m512 vcorr = _mm512_set1_ps(static_cast<float>(corr));
    const __m512 vrstd =
        _mm512_set1_ps(static_cast<float>(1.0 / std::sqrt(var + static_cast<double>(eps))));
    for (c = 0; c < full; c += kW) {
      const __m512 d = _mm512_sub_ps(_mm512_sub_ps(_mm512_loadu_ps(xr + c), vmean), vcorr);
      const __m512 t = _mm512_mul_ps(d, vrstd);
      const __m512 g = _mm512_loadu_ps(gamma + c);
      _mm512_storeu_ps(yr + c, beta != nullptr ? _mm512_fmadd_ps(t, g, _mm512_loadu_ps(beta + c))
                                               : _mm512_mul_ps(t, g));
    }
    if (m) {
      const __m512 d =
          _mm512_sub_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, xr + full), vmean), vcorr);
      const __m512 t = _mm512_mul_ps(d, vrstd);
      const __m512 g = _mm512_maskz_loadu_ps(m, gamma + full);
      _mm512_mask_storeu_ps(yr + full, m,
                            beta != nullptr
                                ? _mm512_fmadd_ps(t, g, _mm512_maskz_loadu_ps(m, beta + full))
                                : _mm512_mul_ps(t, g));
    }
  }
}

// A row whose entries are all -inf (fully masked) becomes all zeros (torch gives NaN).
void softmax_rows(float* x, std::ptrdiff_t ldx, int rows, int cols) {
  assert(rows >= 0 && cols > 0 && ldx >= cols);
  const int full = cols / kW * kW;
  const __mmask16 m = tail_mask(cols - full);
  const __m512 neg_inf = _mm512_set1_ps(-INFINITY);
  for (int r = 0; r < rows; ++r) {
    float* xr = x + r * ldx;
    __m512 vmax = m ? _mm512_mask_loadu_ps(neg_inf, m, xr + full) : neg_inf;
    for (int c = 0; c < full; c += kW) vmax = _mm512_max_ps(vmax, _mm512_loadu_ps(xr + c));
    const float max = _mm512_reduce_max_ps(vmax);
    if (max == -INFINITY) {
      for (int c = 0; c < cols; ++c) xr[c] = 0.0f;
      continue;
    }
    vmax = _mm512_set1_ps(max);
    __m512 s0 = _mm512_setzero_ps(), s1 = _mm512_setzero_ps();
    int c = 0;
    for (; c + 2 * kW <= full; c += 2 * kW) {
      const __m512 e0 = softmax_exp_ps(_mm512_sub_ps(_mm512_loadu_ps(xr + c), vmax));
      const __m512 e1 = softmax_exp_ps(_mm512_sub_ps(_mm512_loadu_ps(xr + c + kW), vmax));
      _mm512_storeu_ps(xr + c, e0);
      _mm512_storeu_ps(xr + c + kW, e1);
      s0 = _mm512_add_ps(s0, e0);
      s1 = _mm512_add_ps(s1, e1);
    }
    if (c < full) {
      const __m512 e0 = softmax_exp_ps(_mm512_sub_ps(_mm512_loadu_ps(xr + c), vmax));
      _mm512_storeu_ps(xr + c, e0);
      s0 = _mm512_add_ps(s0, e0);
    }
    if (m) {
      const __m512 e1 =
          softmax_exp_ps(_mm512_sub_ps(_mm512_mask_loadu_ps(neg_inf, m, xr + full), vmax));
      _mm512_mask_storeu_ps(xr + full, m, e1);
      s1 = _mm512_add_ps(s1, e1);
    }
    const __m512 inv = _mm512_set1_ps(1.0f / _mm512_reduce_add_ps(_mm512_add_ps(s0, s1)));
    for (c = 0; c < full; c += kW)
      _mm512_storeu_ps(xr + c, _mm512_mul_ps(_mm512_loadu_ps(xr + c), inv));
    if (m) {
      _mm512_mask_storeu_ps(xr + full, m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, xr + full), inv));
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
    _mm512_storeu_ps(y + i, _mm512_add_ps(_mm512_loadu_ps(x + i), _mm512_loadu_ps(b + i)));
  }
  if (i < n) {
    const __mmask16 m = tail_mask(static_cast<int>(n - i));
    _mm512_mask_storeu_ps(
        y + i, m, _mm512_add_ps(_mm512_maskz_loadu_ps(m, x + i), _mm512_maskz_loadu_ps(m, b + i)));
  }
}

}  // namespace anomnovic::kernels::avx512
