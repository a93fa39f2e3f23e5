// gemm_ref.cpp: scalar reference GEMM (the oracle, and the kScalar path). Written for
// clarity, not speed; compiled with -ffp-contract=off so that every product and every sum
// is rounded separately, in the order written.
//
// Packed layout: trivial, NR = 1. packed[j * k + kk] = B[kk, j] (= W[j, kk] for nn.Linear),
// i.e. each output column's weights are contiguous along k.
//
// Numerics: per element, acc = 0; for kk in 0..k-1: acc += a[kk] * b[kk] (f32, in order);
// then v = act(acc + bias[j]) + residual[i, j]. GELU uses std::erf, QuickGELU std::exp.
#include <cassert>
#include <cmath>
#include <cstddef>

#include "../kernels_internal.hpp"

namespace anomnovic::kernels::ref {

const int kGemmMr = 1;
const int kGemmNr = 1;
const int kGemmTileM = 64;
const int kGemmTileN = 64;

namespace {

float apply_activation(float x, Activation act) {
  switch (act) {
    case Activation::kNone:
      return x;
    case Activation::kGelu:
      return 0.5f * x * (1.0f + std::erf(x * 0.70710678118654752f));
    case Activation::kQuickGelu:
      return x / (1.0f + std::exp(-1.702f * x));
  }
  return x;
}

}  // namespace

std::size_t gemm_packed_floats(int n, int k) {
  return static_cast<std::size_t>(n) * static_cast<std::size_t>(k);
}

void gemm_pack_nt(const float* w, int n, int k, std::ptrdiff_t ldw, float* packed) {
  assert(n >= 0 && k >= 0 && ldw >= k);
  for (int j = 0; j < n; ++j) {
    for (int kk = 0; kk < k; ++kk)
      packed[static_cast<std::ptrdiff_t>(j) * k + kk] = w[j * ldw + kk];
  }
}

void gemm_pack_nn(const float* b, int k, int n, std::ptrdiff_t ldb, float* packed) {
  assert(n >= 0 && k >= 0 && ldb >= n);
  for (int j = 0; j < n; ++j) {
    for (int kk = 0; kk < k; ++kk)
      packed[static_cast<std::ptrdiff_t>(j) * k + kk] = b[kk * ldb + j];
  }
}

std::size_t gemm_scratch_floats(int /*tile_m*/, int /*k*/) { return 0; }

// Packed A for the reference: a plain row-major [m][k] copy (MR = 1).
std::size_t gemm_packed_a_floats(int m, int k) {
  return static_cast<std::size_t>(m) * static_cast<std::size_t>(k);
}

void gemm_pack_a(const float* a, std::ptrdiff_t lda, int m, int k, int block0, int block1,
                 float* packed) {
  assert(0 <= block0 && block0 <= block1 && block1 <= m);
  for (int i = block0; i < block1; ++i) {
    for (int kk = 0; kk < k; ++kk)
      packed[static_cast<std::ptrdiff_t>(i) * k + kk] = a[i * lda + kk];
  }
}

void gemm(const GemmParams& p, int m0, int m1, int n0, int n1, float* /*scratch*/) {
  assert(0 <= m0 && m0 <= m1 && m1 <= p.m && 0 <= n0 && n0 <= n1 && n1 <= p.n);
  assert((p.packed_a != nullptr || p.lda >= p.k) && p.ldc >= p.n &&
         (p.residual == nullptr || p.ldr >= p.n));
  for (int i = m0; i < m1; ++i) {
    const float* a_row =
        p.packed_a != nullptr ? p.packed_a + static_cast<std::ptrdiff_t>(i) * p.k : p.a + i * p.lda;
    for (int j = n0; j < n1; ++j) {
      const float* b_col = p.packed_b + static_cast<std::ptrdiff_t>(j) * p.k;
      float acc = 0.0f;
      for (int kk = 0; kk < p.k; ++kk) acc += a_row[kk] * b_col[kk];
      if (p.bias != nullptr) acc += p.bias[j];
      float v = apply_activation(acc, p.act);
      // Read the residual before writing c: it may alias c (same element).
      if (p.residual != nullptr) v += p.residual[i * p.ldr + j];
      p.c[i * p.ldc + j] = v;
    }
  }
}

}  // namespace anomnovic::kernels::ref
