// simd_math_avx2.hpp: vectorized f32 transcendentals and activations for AVX2 kernel files
// (include only from files compiled with -mavx2 -mfma). All functions are inline in namespace
// anomnovic::kernels::avx2, so they never collide with the AVX-512 versions. Same algorithms
// and constants as simd_math_avx512.hpp.
//
// Accuracy (measured against double precision over [-10, 10], see test_gemm.cpp):
// - exp_ps: Cephes-style, |rel err| <= ~2 ulp for x in [-87.3, 88.7]; inputs are clamped to
//   that range (so exp(-inf) -> ~1e-38, exp(+inf) -> ~3e38, never inf or nan for finite x).
// - erf_ps: |abs err| <= ~1.5e-7 (about 1-2 ulp): odd Taylor series (11 terms) for |x| < 1,
//   1 - erfc(|x|) above, with erfc from the Chebyshev fit of Numerical Recipes (erfcc,
//   fractional error < 1.2e-7).
// - gelu_ps: 0.5 x (1 + erf(x / sqrt 2)); for x < 0 the factor (1 + erf) is computed as
//   erfc(|x| / sqrt 2) directly, avoiding cancellation (more accurate than torch there).
// - quick_gelu_ps: x / (1 + exp(-1.702 x)).
#pragma once

#include <immintrin.h>

#include "anomnovic/kernels/kernels.hpp"

namespace anomnovic::kernels::avx2 {

inline __m256 exp_ps(__m256 x) {
  x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.3f)), _mm256_set1_ps(88.3f));
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 q = _mm256_set1_ps(1.9875691500e-4f);
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.3981999507e-3f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(8.3334519073e-3f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(4.1665795894e-2f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(1.6666665459e-1f));
  q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(5.0000001201e-1f));
  const __m256 y = _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(q, r), r, r), _mm256_set1_ps(1.0f));
  const __m256i bits =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(bits));
}

// erf(a) for a >= 0 and |a| < 1 region value (odd Taylor series, Horner in a^2).
inline __m256 erf_small_ps(__m256 a) {
  const __m256 a2 = _mm256_mul_ps(a, a);
  // 2/sqrt(pi) * (-1)^n / (n! (2n + 1)), n = 10 .. 0
  __m256 s = _mm256_set1_ps(1.4807192815879218e-08f);
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(-1.6365844691234924e-07f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(1.6462114365889246e-06f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(-1.4925650358406250e-05f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(1.2055332981789664e-04f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(-8.5483270234508520e-04f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(5.2239776254421880e-03f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(-2.6866170645131252e-02f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(1.1283791670955126e-01f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(-3.7612638903183754e-01f));
  s = _mm256_fmadd_ps(s, a2, _mm256_set1_ps(1.1283791670955126e+00f));
  return _mm256_mul_ps(s, a);
}

// erfc(a) for a >= 0 (Numerical Recipes erfcc, fractional error < 1.2e-7).
inline __m256 erfc_pos_ps(__m256 a) {
  const __m256 one = _mm256_set1_ps(1.0f);
  const __m256 t = _mm256_div_ps(one, _mm256_fmadd_ps(_mm256_set1_ps(0.5f), a, one));
  __m256 p = _mm256_set1_ps(0.17087277f);
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(-0.82215223f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(1.48851587f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(-1.13520398f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(0.27886807f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(-0.18628806f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(0.09678418f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(0.37409196f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(1.00002368f));
  p = _mm256_fmadd_ps(p, t, _mm256_set1_ps(-1.26551223f));
  const __m256 e = _mm256_sub_ps(p, _mm256_mul_ps(a, a));
  return _mm256_mul_ps(t, exp_ps(e));
}

inline __m256 erf_ps(__m256 x) {
  const __m256 a = _mm256_andnot_ps(_mm256_set1_ps(-0.0f), x);
  const __m256 small = _mm256_cmp_ps(a, _mm256_set1_ps(1.0f), _CMP_LT_OQ);
  const __m256 big = _mm256_sub_ps(_mm256_set1_ps(1.0f), erfc_pos_ps(a));
  const __m256 r = _mm256_blendv_ps(big, erf_small_ps(a), small);
  // copy the sign of x
  const __m256 sign = _mm256_and_ps(x, _mm256_set1_ps(-0.0f));
  return _mm256_or_ps(r, sign);
}

inline __m256 gelu_ps(__m256 x) {
  const __m256 z = _mm256_mul_ps(x, _mm256_set1_ps(0.70710678118654752f));
  const __m256 a = _mm256_andnot_ps(_mm256_set1_ps(-0.0f), z);
  const __m256 one = _mm256_set1_ps(1.0f);
  const __m256 small = erf_small_ps(a);  // erf(a), a < 1
  const __m256 erfc_a = erfc_pos_ps(a);  // erfc(a)
  const __m256 is_small = _mm256_cmp_ps(a, one, _CMP_LT_OQ);
  const __m256 is_neg = _mm256_cmp_ps(z, _mm256_setzero_ps(), _CMP_LT_OQ);
  const __m256 erf_a = _mm256_blendv_ps(_mm256_sub_ps(one, erfc_a), small, is_small);
  // 1 + erf(z): z >= 0: 1 + erf(a); z < 0: 1 - erf(a) = (a < 1) ? 1 - small : erfc(a)
  __m256 f = _mm256_add_ps(one, erf_a);
  const __m256 neg_f = _mm256_blendv_ps(erfc_a, _mm256_sub_ps(one, small), is_small);
  f = _mm256_blendv_ps(f, neg_f, is_neg);
  return _mm256_mul_ps(_mm256_mul_ps(_mm256_set1_ps(0.5f), x), f);
}

inline __m256 quick_gelu_ps(__m256 x) {
  const __m256 e = exp_ps(_mm256_mul_ps(x, _mm256_set1_ps(-1.702f)));
  return _mm256_div_ps(x, _mm256_add_ps(_mm256_set1_ps(1.0f), e));
}

inline __m256 activation_ps(__m256 x, Activation act) {
  switch (act) {
    case Activation::kGelu:
      return gelu_ps(x);
    case Activation::kQuickGelu:
      return quick_gelu_ps(x);
    case Activation::kNone:
      break;
  }
  return x;
}

}  // namespace anomnovic::kernels::avx2
