// simd_math_avx512.hpp: vectorized f32 transcendentals and activations for AVX-512 kernel
// files (include only from files compiled with the AVX-512 flags). All functions are inline
// in namespace anomnovic::kernels::avx512, so they never collide with the AVX2 versions.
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

namespace anomnovic::kernels::avx512 {

inline __m512 exp_ps(__m512 x) {
  x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-87.3f)), _mm512_set1_ps(88.7f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 q = _mm512_set1_ps(1.9875691500e-4f);
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.3981999507e-3f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(8.3334519073e-3f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(4.1665795894e-2f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.6666665459e-1f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(5.0000001201e-1f));
  const __m512 y = _mm512_add_ps(_mm512_fmadd_ps(_mm512_mul_ps(q, r), r, r), _mm512_set1_ps(1.0f));
  return _mm512_scalef_ps(y, n);
}

// erf(a) for a >= 0 and |a| < 1 region value (odd Taylor series, Horner in a^2).
inline __m512 erf_small_ps(__m512 a) {
  const __m512 a2 = _mm512_mul_ps(a, a);
  // 2/sqrt(pi) * (-1)^n / (n! (2n + 1)), n = 10 .. 0
  __m512 s = _mm512_set1_ps(1.4807192815879218e-08f);
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(-1.6365844691234924e-07f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(1.6462114365889246e-06f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(-1.4925650358406250e-05f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(1.2055332981789664e-04f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(-8.5483270234508520e-04f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(5.2239776254421880e-03f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(-2.6866170645131252e-02f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(1.1283791670955126e-01f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(-3.7612638903183754e-01f));
  s = _mm512_fmadd_ps(s, a2, _mm512_set1_ps(1.1283791670955126e+00f));
  return _mm512_mul_ps(s, a);
}

// erfc(a) for a >= 0 (Numerical Recipes erfcc, fractional error < 1.2e-7).
inline __m512 erfc_pos_ps(__m512 a) {
  const __m512 one = _mm512_set1_ps(1.0f);
  const __m512 t = _mm512_div_ps(one, _mm512_fmadd_ps(_mm512_set1_ps(0.5f), a, one));
  __m512 p = _mm512_set1_ps(0.17087277f);
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(-0.82215223f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(1.48851587f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(-1.13520398f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(0.27886807f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(-0.18628806f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(0.09678418f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(0.37409196f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(1.00002368f));
  p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(-1.26551223f));
  const __m512 e = _mm512_sub_ps(p, _mm512_mul_ps(a, a));
  return _mm512_mul_ps(t, exp_ps(e));
}

inline __m512 erf_ps(__m512 x) {
  const __m512 a = _mm512_abs_ps(x);
  const __mmask16 small = _mm512_cmp_ps_mask(a, _mm512_set1_ps(1.0f), _CMP_LT_OQ);
  const __m512 big = _mm512_sub_ps(_mm512_set1_ps(1.0f), erfc_pos_ps(a));
  const __m512 r = _mm512_mask_blend_ps(small, big, erf_small_ps(a));
  // copy the sign of x
  const __m512 sign = _mm512_and_ps(x, _mm512_set1_ps(-0.0f));
  return _mm512_or_ps(r, sign);
}

inline __m512 gelu_ps(__m512 x) {
  const __m512 z = _mm512_mul_ps(x, _mm512_set1_ps(0.70710678118654752f));
  const __m512 a = _mm512_abs_ps(z);
  const __m512 one = _mm512_set1_ps(1.0f);
  const __m512 small = erf_small_ps(a);  // erf(a), a < 1
  const __m512 erfc_a = erfc_pos_ps(a);  // erfc(a)
  const __mmask16 is_small = _mm512_cmp_ps_mask(a, one, _CMP_LT_OQ);
  const __mmask16 is_neg = _mm512_cmp_ps_mask(z, _mm512_setzero_ps(), _CMP_LT_OQ);
  const __m512 erf_a = _mm512_mask_blend_ps(is_small, _mm512_sub_ps(one, erfc_a), small);
  // 1 + erf(z): z >= 0: 1 + erf(a); z < 0: 1 - erf(a) = (a < 1) ? 1 - small : erfc(a)
  __m512 f = _mm512_add_ps(one, erf_a);
  const __m512 neg_f = _mm512_mask_blend_ps(is_small, erfc_a, _mm512_sub_ps(one, small));
  f = _mm512_mask_blend_ps(is_neg, f, neg_f);
  return _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5f), x), f);
}

inline __m512 quick_gelu_ps(__m512 x) {
  const __m512 e = exp_ps(_mm512_mul_ps(x, _mm512_set1_ps(-1.702f)));
  return _mm512_div_ps(x, _mm512_add_ps(_mm512_set1_ps(1.0f), e));
}

inline __m512 activation_ps(__m512 x, Activation act) {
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

}  // namespace anomnovic::kernels::avx512
