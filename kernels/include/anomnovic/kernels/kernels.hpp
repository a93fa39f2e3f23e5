// kernels.hpp: the SIMD compute kernels, as a table of function pointers per ISA.
//
//   const KernelTable& k = kernel_table(Isa::kAvx512);
//   std::vector<float> packed(k.gemm_packed_floats(n, kdim));
//   k.gemm_pack_nt(weight, n, kdim, kdim, packed.data());      // once, at build time
//   GemmParams p{...};  p.packed_b = packed.data();
//   k.gemm(p, 0, m, 0, n, scratch);                              // per tile, per frame
//
// Contract shared by every kernel:
// - Kernels never allocate, lock, throw or report errors. Preconditions are asserted in
//   debug builds; validation happens once, when a graph is built.
// - Kernels are deterministic: an output element's value depends only on the inputs,
//   never on how the output was cut into tiles or which thread computes it. The graph
//   relies on this to give bit-identical results for any thread count and placement.
// - Reductions run in a fixed order inside one call; kernels are never split along a
//   reduction dimension.
// - Pointers are to f32, row-major, with explicit leading dimensions (in elements).
#pragma once

#include <cstddef>
#include <cstdint>

#include "anomnovic/kernels/cpu_features.hpp"

namespace anomnovic::kernels {

enum class Activation : int {
  kNone = 0,
  kGelu = 1,       // exact: 0.5 x (1 + erf(x / sqrt 2)) (torch nn.GELU default)
  kQuickGelu = 2,  // x * sigmoid(1.702 x) (OpenAI CLIP)
};

// C[m, n] = act(sum_k A[m, k] * B[k, n] + bias[n]) + residual[m, n]
// B is given pre-packed (gemm_pack_nt / gemm_pack_nn of the same table).
// `residual` may alias `c` exactly (same pointer and same leading dimension): x += f(x).
// `a` must not alias `c`.
struct GemmParams {
  int m = 0;
  int n = 0;
  int k = 0;
  const float* a = nullptr;
  std::ptrdiff_t lda = 0;
  const float* packed_b = nullptr;
  const float* bias = nullptr;      // [n] or null
  const float* residual = nullptr;  // [m, ldr] or null; added after the activation
  std::ptrdiff_t ldr = 0;
  float* c = nullptr;
  std::ptrdiff_t ldc = 0;
  Activation act = Activation::kNone;
  // Optional: A already packed by gemm_pack_a (all m rows, all k) in this table's layout.
  // Then `a` is not read and tile bounds m0 must be multiples of gemm_mr. Packing A once per
  // GEMM lets many column tiles share it instead of each packing all of A again.
  const float* packed_a = nullptr;
};

// Scaled dot-product attention for one head and a block of query rows:
//   O[i, :] = softmax_j(scale * Q[i, :] . K[j, :] + mask(i, j)) V[j, :]
// Q rows [q0, q1) of [n_q, head_dim], K and V [n_kv, head_dim], each with its own
// leading dimension (so a head is a column slice of a fused qkv buffer).
// mask: kNone, or kCausalPrefix: query i sees key j iff j <= i + kv_offset or
// j < prefix (NOVIC: the prefix block is fully visible, causal after it).
enum class AttentionMask : int { kNone = 0, kCausalPrefix = 1 };
struct AttentionParams {
  int n_q = 0;
  int n_kv = 0;
  int head_dim = 0;
  float scale = 1.0f;
  const float* q = nullptr;
  std::ptrdiff_t ldq = 0;
  const float* k = nullptr;
  std::ptrdiff_t ldk = 0;
  const float* v = nullptr;
  std::ptrdiff_t ldv = 0;
  float* o = nullptr;
  std::ptrdiff_t ldo = 0;
  AttentionMask mask = AttentionMask::kNone;
  int prefix = 0;     // kCausalPrefix: keys [0, prefix) always visible
  int kv_offset = 0;  // kCausalPrefix: absolute position of query row 0 minus that of key row 0
};

struct KernelTable {
  Isa isa = Isa::kScalar;

  // --- GEMM -------------------------------------------------------------------------
  int gemm_mr = 1;  // micro-tile rows
  int gemm_nr = 1;  // micro-tile columns: tile column bounds n0 must be a multiple of it
  // Tile sizes the graph should cut a GEMM's output into (multiples of mr / nr).
  int gemm_tile_m = 64;
  int gemm_tile_n = 256;
  // Floats needed for the packed form of a [k, n] B (includes padding).
  std::size_t (*gemm_packed_floats)(int n, int k) = nullptr;
  // Pack B from nn.Linear layout W[n, k] (row-major, leading dim ldw >= k): B = W^T.
  void (*gemm_pack_nt)(const float* w, int n, int k, std::ptrdiff_t ldw, float* packed) = nullptr;
  // Pack B given directly as [k, n] (row-major, leading dim ldb >= n).
  void (*gemm_pack_nn)(const float* b, int k, int n, std::ptrdiff_t ldb, float* packed) = nullptr;
  // Floats needed to pack all of an [m, k] A (includes padding).
  std::size_t (*gemm_packed_a_floats)(int m, int k) = nullptr;
  // Packs row blocks [block0, block1) (each gemm_mr rows; the last may be partial) of A
  // [m, k] (leading dim lda) into `packed` (sized by gemm_packed_a_floats(m, k)). Blocks are
  // independent, so several workers can pack disjoint block ranges at once.
  void (*gemm_pack_a)(const float* a, std::ptrdiff_t lda, int m, int k, int block0, int block1,
                      float* packed) = nullptr;
  // Per-call scratch (floats) a gemm over a tile of at most tile_m rows with this k needs.
  std::size_t (*gemm_scratch_floats)(int tile_m, int k) = nullptr;
  // Compute output rows [m0, m1) and columns [n0, n1) of p. n0 % gemm_nr == 0;
  // n1 % gemm_nr == 0 or n1 == p.n. scratch: gemm_scratch_floats(m1 - m0, p.k) floats,
  // 64-byte aligned, owned by the calling worker.
  void (*gemm)(const GemmParams& p, int m0, int m1, int n0, int n1, float* scratch) = nullptr;

  // --- element-wise and row ops ---------------------------------------------------------
  // y[r, :] = (x[r, :] - mean) / sqrt(var + eps) * gamma + beta   (beta may be null)
  // Biased variance, as torch. x may equal y.
  void (*layer_norm)(const float* x, std::ptrdiff_t ldx, float* y, std::ptrdiff_t ldy, int rows,
                     int cols, const float* gamma, const float* beta, float eps) = nullptr;
  // In place, numerically stable (max subtracted): x[r, :] = softmax(x[r, :]).
  void (*softmax_rows)(float* x, std::ptrdiff_t ldx, int rows, int cols) = nullptr;
  // In place activation over n contiguous floats.
  void (*activation)(float* x, std::size_t n, Activation act) = nullptr;
  // y[i] = x[i] + b[i] over n floats (y may equal x).
  void (*add)(const float* x, const float* b, float* y, std::size_t n) = nullptr;

  // --- attention ----------------------------------------------------------------------
  // Query rows [q0, q1) of one head. scratch: attention_scratch_floats(q1 - q0, n_kv,
  // head_dim) floats, 64-byte aligned, owned by the calling worker.
  std::size_t (*attention_scratch_floats)(int rows, int n_kv, int head_dim) = nullptr;
  void (*attention)(const AttentionParams& p, int q0, int q1, float* scratch) = nullptr;
};

// The table for an ISA. Asserts isa_supported(isa) in debug builds.
const KernelTable& kernel_table(Isa isa) noexcept;

// --- image helpers (ISA-independent, scalar) ----------------------------------------------
// Patchify for a conv with kernel = stride = patch: image [channels, height, width] (planar)
// -> rows [grid_h * grid_w, channels * patch * patch] in torch's conv weight order (c, ky, kx),
// so that patch embedding is rows @ W^T with W = conv.weight.reshape(out, -1).
// Rows [r0, r1) of the output only (tiling along output rows).
void patchify_f32(const float* image, int channels, int height, int width, int patch, float* rows,
                  int r0, int r1) noexcept;

}  // namespace anomnovic::kernels
