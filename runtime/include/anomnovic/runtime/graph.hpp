// graph.hpp: a frozen, shape-specialised execution plan: a fixed list of nodes, each cut
// into a fixed set of tiles along its output dimensions only.
//
// Life cycle: a model (e.g. MaeModel) builds a Graph once, at configure time: it plans the
// arena, packs weights, and appends nodes. run() is then called every frame: it executes the
// same nodes, in the same order, each as one WorkerPool::run() with a barrier after it.
// run() never allocates, never locks, never throws. Because every tile's arithmetic is fixed
// (kernels are deterministic and never split a reduction), outputs are bit-identical for the
// same input whatever the number of workers, the placement, or the load on the machine.
//
// Tiles receive the worker index so they can use that worker's scratch slice.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "anomnovic/kernels/kernels.hpp"
#include "anomnovic/runtime/arena.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::runtime {

// One node. `tiles(ctx, batch)` says how many tiles the node has at this batch size
// (batch is fixed per run() call); `run_tile` computes one.
struct NodeOps {
  int (*tiles)(const void* ctx, int batch) noexcept;
  void (*run_tile)(void* ctx, int tile, int worker, int batch) noexcept;
};

struct NodeTime {
  const char* name;
  std::int64_t ns;
};

class Graph {
 public:
  Graph() = default;
  Graph(Graph&&) noexcept = default;
  Graph& operator=(Graph&&) noexcept = default;
  Graph(const Graph&) = delete;
  Graph& operator=(const Graph&) = delete;

  // --- build time ---------------------------------------------------------------------
  // Takes ownership of ctx (a node context created with std::make_unique<T>).
  template <class Ctx>
  Ctx* add_node(std::string name, std::unique_ptr<Ctx> ctx) {
    Ctx* raw = ctx.get();
    Node n;
    n.name = std::move(name);
    n.ops = Ctx::kOps;
    n.ctx = raw;
    n.owner = std::shared_ptr<void>(ctx.release(), [](void* p) { delete static_cast<Ctx*>(p); });
    nodes_.push_back(std::move(n));
    times_.push_back(NodeTime{nullptr, 0});
    return raw;
  }
  // Finalises the node list (names for timing) and fixes the pool and placement.
  void finalize(WorkerPool* pool, Placement placement, int max_batch);

  // --- run time -------------------------------------------------------------------------
  // 1 <= batch <= max_batch (asserted). With timing on, per-node wall times are recorded.
  void run(int batch) noexcept;
  void set_timing(bool on) noexcept { timing_ = on; }
  const std::vector<NodeTime>& last_node_times() const noexcept { return times_; }

  std::size_t node_count() const noexcept { return nodes_.size(); }
  int max_batch() const noexcept { return max_batch_; }
  Placement placement() const noexcept { return placement_; }
  void set_placement(Placement p) noexcept { placement_ = p; }
  WorkerPool* pool() const noexcept { return pool_; }

 private:
  struct Node {
    std::string name;
    NodeOps ops{};
    void* ctx = nullptr;
    std::shared_ptr<void> owner;
  };
  struct Job {
    const Node* node;
    int batch;
  };
  static void run_job_tile(void* job, int tile, int worker) noexcept;

  std::vector<Node> nodes_;
  std::vector<NodeTime> times_;
  WorkerPool* pool_ = nullptr;
  Placement placement_ = Placement::kDynamic;
  int max_batch_ = 1;
  bool timing_ = false;
};

// --- reusable node kinds -------------------------------------------------------------------
// All pointers point into the graph's arena or packed-weight buffers; all sizes are fixed at
// build time except the item count, which is `batch` for per-item nodes.

// out = act(A W^T + bias) + residual over `items` independent items (or one item of
// m_per_item * batch rows when rows_scale_with_batch). Tiles: items x ceil(m/tile_m) x
// ceil(n/tile_n).
struct GemmNode {
  static const NodeOps kOps;
  const kernels::KernelTable* table = nullptr;
  kernels::GemmParams p;              // m = rows per item (at batch 1 if rows_scale_with_batch)
  bool rows_scale_with_batch = true;  // true: one item, m * batch rows; false: batch items
  std::ptrdiff_t a_item_stride = 0;   // elements between items (per-item mode)
  std::ptrdiff_t c_item_stride = 0;
  std::ptrdiff_t residual_item_stride = 0;  // 0: the same residual for every item (broadcast)
  int tile_m = 64;
  int tile_n = 256;
  float* scratch = nullptr;  // worker w uses scratch + w * scratch_stride
  std::size_t scratch_stride = 0;
};

// Packs a GEMM's A once (gemm_pack_a) so that all of the GEMM's column tiles share it.
// A is [rows_per_item * batch, k]. Tiles: groups of blocks_per_tile micro-row blocks.
struct PackANode {
  static const NodeOps kOps;
  const kernels::KernelTable* table = nullptr;
  const float* a = nullptr;
  std::ptrdiff_t lda = 0;
  int rows_per_item = 0;
  int k = 0;
  float* packed = nullptr;
  int blocks_per_tile = 4;
};

// Tile sizes for a GEMM output of m x n, from the shape alone (never from the thread count).
// Small m (one image's tokens) is not cut at all: each tile then reads only its own columns
// of B, so workers never stream the same weights twice, and A is packed once per tile.
// Columns are cut into ~16 tiles of whole micro-panels, enough for a dynamic split to even out
// when one worker is slowed down. (With A packed once per GEMM by a PackANode, more column
// tiles cost nothing extra; without it each tile packs all of A again.)
inline constexpr int kGemmMaxTileM = 256;
void choose_gemm_tiles(const kernels::KernelTable& t, int m, int n, int* tile_m, int* tile_n);

// y = layer_norm(x) over rows (rows_per_item * batch rows). Tiles of tile_rows rows.
struct LayerNormNode {
  static const NodeOps kOps;
  const kernels::KernelTable* table = nullptr;
  const float* x = nullptr;
  std::ptrdiff_t ldx = 0;
  float* y = nullptr;
  std::ptrdiff_t ldy = 0;
  int rows_per_item = 0;
  int cols = 0;
  const float* gamma = nullptr;
  const float* beta = nullptr;
  float eps = 1e-6f;
  int tile_rows = 16;
};

// Multi-head self-attention on a fused qkv buffer [items][n][3 * heads * head_dim] (q | k | v,
// head h = columns h*head_dim..): out [items][n][heads * head_dim]. Tiles: items x heads x
// query blocks.
struct AttentionNode {
  static const NodeOps kOps;
  const kernels::KernelTable* table = nullptr;
  const float* qkv = nullptr;
  float* out = nullptr;
  int n = 0;
  int heads = 0;
  int head_dim = 0;
  int q_block = 64;
  float scale = 1.0f;
  float* scratch = nullptr;
  std::size_t scratch_stride = 0;
};

// Copies a fixed row (e.g. cls_token + pos_embed[0]) into row `row` of every item.
struct SetRowNode {
  static const NodeOps kOps;
  const float* src = nullptr;
  int cols = 0;
  float* dst = nullptr;  // item i row: dst + i * item_stride
  std::ptrdiff_t item_stride = 0;
};

// Image [items][channels][h][w] -> patch rows [items][grid*grid][channels*p*p].
struct PatchifyNode {
  static const NodeOps kOps;
  const float* image = nullptr;
  float* rows = nullptr;
  int channels = 0;
  int height = 0;
  int width = 0;
  int patch = 0;
  int tile_rows = 28;
};

// Per-patch predictions [items][gh*gw][p*p*C] (channel fastest) -> image [items][C][H][W].
struct UnpatchifyNode {
  static const NodeOps kOps;
  const float* pred = nullptr;
  std::ptrdiff_t ld_pred = 0;
  std::ptrdiff_t pred_item_stride = 0;  // elements between items' first patch rows
  float* image = nullptr;
  int channels = 0;
  int grid_h = 0;
  int grid_w = 0;
  int patch = 0;
};

}  // namespace anomnovic::runtime
