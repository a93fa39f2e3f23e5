// kernels_internal.hpp: what each ISA's kernel files define. dispatch.cpp puts these into
// one KernelTable per ISA. Every ISA namespace (ref, avx2, avx512) defines all of them;
// per-ISA files are compiled with that ISA's flags only.
#pragma once

#include "anomnovic/kernels/kernels.hpp"

#define ANOMNOVIC_DECLARE_ISA_KERNELS(ns)                                                     \
  namespace ns {                                                                              \
  extern const int kGemmMr;                                                                   \
  extern const int kGemmNr;                                                                   \
  extern const int kGemmTileM;                                                                \
  extern const int kGemmTileN;                                                                \
  std::size_t gemm_packed_floats(int n, int k);                                               \
  void gemm_pack_nt(const float* w, int n, int k, std::ptrdiff_t ldw, float* packed);         \
  void gemm_pack_nn(const float* b, int k, int n, std::ptrdiff_t ldb, float* packed);         \
  std::size_t gemm_scratch_floats(int tile_m, int k);                                         \
  std::size_t gemm_packed_a_floats(int m, int k);                                             \
  void gemm_pack_a(const float* a, std::ptrdiff_t lda, int m, int k, int block0, int block1,  \
                   float* packed);                                                            \
  void gemm(const GemmParams& p, int m0, int m1, int n0, int n1, float* scratch);             \
  void layer_norm(const float* x, std::ptrdiff_t ldx, float* y, std::ptrdiff_t ldy, int rows, \
                  int cols, const float* gamma, const float* beta, float eps);                \
  void softmax_rows(float* x, std::ptrdiff_t ldx, int rows, int cols);                        \
  void activation(float* x, std::size_t n, Activation act);                                   \
  void add(const float* x, const float* b, float* y, std::size_t n);                          \
  }

namespace anomnovic::kernels {
ANOMNOVIC_DECLARE_ISA_KERNELS(ref)
ANOMNOVIC_DECLARE_ISA_KERNELS(avx2)
ANOMNOVIC_DECLARE_ISA_KERNELS(avx512)

// Attention is written once on top of a table's gemm/softmax entries (attention.cpp).
std::size_t attention_scratch_floats_for(const KernelTable& t, int rows, int n_kv, int head_dim);
void attention_with(const KernelTable& t, const AttentionParams& p, int q0, int q1, float* scratch);
}  // namespace anomnovic::kernels
