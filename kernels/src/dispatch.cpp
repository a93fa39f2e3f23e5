// dispatch.cpp: one KernelTable per ISA, built once from the per-ISA definitions.
#include <cassert>

#include "kernels_internal.hpp"

namespace anomnovic::kernels {
namespace {

#define ANOMNOVIC_ATTENTION_THUNKS(ns)                                  \
  std::size_t ns##_attention_scratch(int rows, int n_kv, int head_dim); \
  void ns##_attention(const AttentionParams& p, int q0, int q1, float* scratch);

ANOMNOVIC_ATTENTION_THUNKS(ref)
ANOMNOVIC_ATTENTION_THUNKS(avx2)
ANOMNOVIC_ATTENTION_THUNKS(avx512)

#define ANOMNOVIC_MAKE_TABLE(ns, isa_value)              \
  KernelTable make_##ns() {                              \
    KernelTable t;                                       \
    t.isa = isa_value;                                   \
    t.gemm_mr = ns::kGemmMr;                             \
    t.gemm_nr = ns::kGemmNr;                             \
    t.gemm_tile_m = ns::kGemmTileM;                      \
    t.gemm_tile_n = ns::kGemmTileN;                      \
    t.gemm_packed_floats = ns::gemm_packed_floats;       \
    t.gemm_pack_nt = ns::gemm_pack_nt;                   \
    t.gemm_pack_nn = ns::gemm_pack_nn;                   \
    t.gemm_scratch_floats = ns::gemm_scratch_floats;     \
    t.gemm_packed_a_floats = ns::gemm_packed_a_floats;   \
    t.gemm_pack_a = ns::gemm_pack_a;                     \
    t.gemm = ns::gemm;                                   \
    t.layer_norm = ns::layer_norm;                       \
    t.softmax_rows = ns::softmax_rows;                   \
    t.activation = ns::activation;                       \
    t.add = ns::add;                                     \
    t.attention_scratch_floats = ns##_attention_scratch; \
    t.attention = ns##_attention;                        \
    return t;                                            \
  }

ANOMNOVIC_MAKE_TABLE(ref, Isa::kScalar)
ANOMNOVIC_MAKE_TABLE(avx2, Isa::kAvx2)
ANOMNOVIC_MAKE_TABLE(avx512, Isa::kAvx512)

const KernelTable kTables[] = {make_ref(), make_avx2(), make_avx512()};

#define ANOMNOVIC_DEFINE_ATTENTION_THUNKS(ns, index)                              \
  std::size_t ns##_attention_scratch(int rows, int n_kv, int head_dim) {          \
    return attention_scratch_floats_for(kTables[index], rows, n_kv, head_dim);    \
  }                                                                               \
  void ns##_attention(const AttentionParams& p, int q0, int q1, float* scratch) { \
    attention_with(kTables[index], p, q0, q1, scratch);                           \
  }

ANOMNOVIC_DEFINE_ATTENTION_THUNKS(ref, 0)
ANOMNOVIC_DEFINE_ATTENTION_THUNKS(avx2, 1)
ANOMNOVIC_DEFINE_ATTENTION_THUNKS(avx512, 2)

}  // namespace

const KernelTable& kernel_table(Isa isa) noexcept {
  assert(isa_supported(isa));
  return kTables[static_cast<int>(isa)];
}

}  // namespace anomnovic::kernels
