// ops_ref.cpp: scalar reference (the oracle, and the kScalar path) for the row and
// element-wise ops. Written for clarity; compiled with -ffp-contract=off.
//
// Numerics: row sums (layer norm mean/variance, softmax denominator) accumulate in double,
// the normalisation itself is evaluated in double and rounded once; softmax values are f32.
// Transcendentals use the C library (erff, expf: < 1 ulp).
#include <cassert>
#include <cmath>
#include <cstddef>
#include <limits>

#include "kernels_internal.hpp"

namespace anomnovic::kernels::ref {

void layer_norm(const float* x, std::ptrdiff_t ldx, float* y, std::ptrdiff_t ldy, int rows,
                int cols, const float* gamma, const float* beta, float eps) {
  assert(rows >= 0 && cols > 0 && ldx >= cols && ldy >= cols && gamma != nullptr);
  for (int r = 0; r < rows; ++r) {
    const float* xr = x + r * ldx;
    float* yr = y + r * ldy;
    double sum = 0.0;
    for (int c = 0; c < cols; ++c) sum += xr[c];
    const double mean = sum / cols;
    double sq = 0.0;
    for (int c = 0; c < cols; ++c) {
      const double d = xr[c] - mean;
      sq += d * d;
    }
    const double var = sq / cols;  // biased, as torch
    const double rstd = 1.0 / std::sqrt(var + static_cast<double>(eps));
    for (int c = 0; c < cols; ++c) {
      const double v = (xr[c] - mean) * rstd * gamma[c];
      yr[c] = static_cast<float>(beta != nullptr ? v + beta[c] : v);
    }
  }
}

// A row whose entries are all -inf (fully masked) becomes all zeros (torch gives NaN).
void softmax_rows(float* x, std::ptrdiff_t ldx, int rows, int cols) {
  assert(rows >= 0 && cols > 0 && ldx >= cols);
  for (int r = 0; r < rows; ++r) {
    float* xr = x + r * ldx;
    float max = -std::numeric_limits<float>::infinity();
    for (int c = 0; c < cols; ++c) max = xr[c] > max ? xr[c] : max;
    if (max == -std::numeric_limits<float>::infinity()) {
      for (int c = 0; c < cols; ++c) xr[c] = 0.0f;
      continue;
    }
    double sum = 0.0;
    for (int c = 0; c < cols; ++c) {
      const float e = std::exp(xr[c] - max);  // exp(-inf) == 0 exactly
      xr[c] = e;
      sum += e;
    }
    const float inv = static_cast<float>(1.0 / sum);
    for (int c = 0; c < cols; ++c) xr[c] *= inv;
  }
}

void activation(float* x, std::size_t n, Activation act) {
  switch (act) {
    case Activation::kNone:
      return;
    case Activation::kGelu: {
      // x Phi(x) with Phi(x) = erfc(-x / sqrt 2) / 2: no cancellation for x < 0.
      const float kSqrtHalf = 0.70710678118654752f;
      for (std::size_t i = 0; i < n; ++i) x[i] = 0.5f * x[i] * std::erfc(-x[i] * kSqrtHalf);
      return;
    }
    case Activation::kQuickGelu:
      for (std::size_t i = 0; i < n; ++i) x[i] = x[i] / (1.0f + std::exp(-1.702f * x[i]));
      return;
  }
}

void add(const float* x, const float* b, float* y, std::size_t n) {
  for (std::size_t i = 0; i < n; ++i) y[i] = x[i] + b[i];
}

}  // namespace anomnovic::kernels::ref
