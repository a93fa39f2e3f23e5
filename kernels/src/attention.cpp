// attention.cpp: one head of scaled dot-product attention for a block of query rows, written
// once on top of a KernelTable's gemm_pack_nt / gemm_pack_nn / gemm / softmax_rows.
//
//   Qs = scale * Q[q0:q1]                    (copied into scratch; scaling Q, not the scores,
//                                             costs rows*head_dim instead of rows*n_kv)
//   S  = Qs K^T                              (K packed with gemm_pack_nt: B = K^T)
//   S[r, j] = -inf where the mask hides key j from query q0 + r
//   S  = softmax_rows(S)                     (a fully masked row gives zeros, so O row = 0)
//   O[q0:q1] = S V                           (V packed with gemm_pack_nn)
//
// Determinism: every step is row-independent (gemm's contract, softmax per row, mask per
// row), so a query row's output is bit-identical whichever block [q0, q1) it is computed in.
// K and V are re-packed on every call; that is O(n_kv * head_dim), small next to the two
// O(rows * n_kv * head_dim) products for the block sizes the graph uses.
#include <algorithm>
#include <cassert>
#include <cstddef>
#include <cstdint>
#include <limits>

#include "kernels_internal.hpp"

namespace anomnovic::kernels {
namespace {

constexpr std::size_t kAlignFloats = 16;  // 64 bytes

constexpr std::size_t round_up(std::size_t n) {
  return (n + kAlignFloats - 1) / kAlignFloats * kAlignFloats;
}

// Sub-buffer sizes (floats, each a multiple of 64 bytes), in scratch order.
struct Layout {
  std::size_t ldq;  // scaled Q block, [rows, ldq]
  std::size_t lds;  // scores, [rows, lds]
  std::size_t q_floats;
  std::size_t kt_floats;
  std::size_t v_floats;
  std::size_t s_floats;
  std::size_t gemm_floats;
  std::size_t total() const { return q_floats + kt_floats + v_floats + s_floats + gemm_floats; }
};

Layout layout_for(const KernelTable& t, int rows, int n_kv, int head_dim) {
  Layout l;
  l.ldq = round_up(static_cast<std::size_t>(head_dim));
  l.lds = round_up(static_cast<std::size_t>(n_kv));
  l.q_floats = static_cast<std::size_t>(rows) * l.ldq;
  l.kt_floats = round_up(t.gemm_packed_floats(n_kv, head_dim));
  l.v_floats = round_up(t.gemm_packed_floats(head_dim, n_kv));
  l.s_floats = static_cast<std::size_t>(rows) * l.lds;
  l.gemm_floats =
      round_up(std::max(t.gemm_scratch_floats(rows, head_dim), t.gemm_scratch_floats(rows, n_kv)));
  return l;
}

}  // namespace

std::size_t attention_scratch_floats_for(const KernelTable& t, int rows, int n_kv, int head_dim) {
  return layout_for(t, rows, n_kv, head_dim).total();
}

void attention_with(const KernelTable& t, const AttentionParams& p, int q0, int q1,
                    float* scratch) {
  assert(0 <= q0 && q0 < q1 && q1 <= p.n_q);
  assert(p.n_kv > 0 && p.head_dim > 0);
  assert(p.ldq >= p.head_dim && p.ldk >= p.head_dim && p.ldv >= p.head_dim && p.ldo >= p.head_dim);
  assert(reinterpret_cast<std::uintptr_t>(scratch) % 64 == 0);
  const int rows = q1 - q0;
  const Layout l = layout_for(t, rows, p.n_kv, p.head_dim);
  float* qs = scratch;
  float* kt = qs + l.q_floats;
  float* vp = kt + l.kt_floats;
  float* s = vp + l.v_floats;
  float* gs = s + l.s_floats;

  for (int r = 0; r < rows; ++r) {
    const float* src = p.q + static_cast<std::ptrdiff_t>(q0 + r) * p.ldq;
    float* dst = qs + static_cast<std::size_t>(r) * l.ldq;
    for (int d = 0; d < p.head_dim; ++d) dst[d] = p.scale * src[d];
  }
  t.gemm_pack_nt(p.k, p.n_kv, p.head_dim, p.ldk, kt);

  GemmParams g;
  g.m = rows;
  g.n = p.n_kv;
  g.k = p.head_dim;
  g.a = qs;
  g.lda = static_cast<std::ptrdiff_t>(l.ldq);
  g.packed_b = kt;
  g.c = s;
  g.ldc = static_cast<std::ptrdiff_t>(l.lds);
  t.gemm(g, 0, rows, 0, p.n_kv, gs);

  if (p.mask == AttentionMask::kCausalPrefix) {
    const float neg_inf = -std::numeric_limits<float>::infinity();
    for (int r = 0; r < rows; ++r) {
      // Keys [0, visible) are seen: j <= i + kv_offset or j < prefix.
      const long causal = static_cast<long>(q0 + r) + p.kv_offset + 1;
      const long visible =
          std::clamp(std::max(causal, static_cast<long>(p.prefix)), 0L, static_cast<long>(p.n_kv));
      float* sr = s + static_cast<std::size_t>(r) * l.lds;
      for (long j = visible; j < p.n_kv; ++j) sr[j] = neg_inf;
    }
  }
  t.softmax_rows(s, static_cast<std::ptrdiff_t>(l.lds), rows, p.n_kv);

  t.gemm_pack_nn(p.v, p.n_kv, p.head_dim, p.ldv, vp);
  g.n = p.head_dim;
  g.k = p.n_kv;
  g.a = s;
  g.lda = static_cast<std::ptrdiff_t>(l.lds);
  g.packed_b = vp;
  g.c = p.o + static_cast<std::ptrdiff_t>(q0) * p.ldo;
  g.ldc = p.ldo;
  t.gemm(g, 0, rows, 0, p.head_dim, gs);
}

}  // namespace anomnovic::kernels
