#include "anomnovic/runtime/graph.hpp"

#include <algorithm>
#include <cassert>
#include <cstring>
#include <ctime>

namespace anomnovic::runtime {
namespace {

std::int64_t now_ns() noexcept {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1000000000 + ts.tv_nsec;
}

int ceil_div(int a, int b) noexcept { return (a + b - 1) / b; }

// ---- GemmNode ------------------------------------------------------------------------------
int gemm_tiles(const void* vctx, int batch) noexcept {
  const auto& c = *static_cast<const GemmNode*>(vctx);
  const int items = c.rows_scale_with_batch ? 1 : batch;
  const int m = c.rows_scale_with_batch ? c.p.m * batch : c.p.m;
  return items * ceil_div(m, c.tile_m) * ceil_div(c.p.n, c.tile_n);
}

void gemm_tile(void* vctx, int tile, int worker, int batch) noexcept {
  const auto& c = *static_cast<const GemmNode*>(vctx);
  const int m = c.rows_scale_with_batch ? c.p.m * batch : c.p.m;
  const int tm = ceil_div(m, c.tile_m);
  const int tn = ceil_div(c.p.n, c.tile_n);
  const int item = tile / (tm * tn);
  const int rest = tile % (tm * tn);
  const int ti = rest / tn;
  const int tj = rest % tn;
  kernels::GemmParams p = c.p;
  p.m = m;
  if (!c.rows_scale_with_batch) {
    p.a += item * c.a_item_stride;
    p.c += item * c.c_item_stride;
    if (p.residual != nullptr) p.residual += item * c.residual_item_stride;
  }
  const int m0 = ti * c.tile_m;
  const int n0 = tj * c.tile_n;
  c.table->gemm(p, m0, std::min(m, m0 + c.tile_m), n0, std::min(c.p.n, n0 + c.tile_n),
                c.scratch + static_cast<std::size_t>(worker) * c.scratch_stride);
}

// ---- PackANode ----------------------------------------------------------------------------
int pack_a_tiles(const void* vctx, int batch) noexcept {
  const auto& c = *static_cast<const PackANode*>(vctx);
  const int blocks = ceil_div(c.rows_per_item * batch, c.table->gemm_mr);
  return ceil_div(blocks, c.blocks_per_tile);
}

void pack_a_tile(void* vctx, int tile, int, int batch) noexcept {
  const auto& c = *static_cast<const PackANode*>(vctx);
  const int m = c.rows_per_item * batch;
  const int blocks = ceil_div(m, c.table->gemm_mr);
  const int b0 = tile * c.blocks_per_tile;
  c.table->gemm_pack_a(c.a, c.lda, m, c.k, b0, std::min(blocks, b0 + c.blocks_per_tile), c.packed);
}

// ---- LayerNormNode -------------------------------------------------------------------------
int layer_norm_tiles(const void* vctx, int batch) noexcept {
  const auto& c = *static_cast<const LayerNormNode*>(vctx);
  return ceil_div(c.rows_per_item * batch, c.tile_rows);
}

void layer_norm_tile(void* vctx, int tile, int, int batch) noexcept {
  const auto& c = *static_cast<const LayerNormNode*>(vctx);
  const int rows = c.rows_per_item * batch;
  const int r0 = tile * c.tile_rows;
  const int r1 = std::min(rows, r0 + c.tile_rows);
  c.table->layer_norm(c.x + r0 * c.ldx, c.ldx, c.y + r0 * c.ldy, c.ldy, r1 - r0, c.cols, c.gamma,
                      c.beta, c.eps);
}

// ---- AttentionNode -------------------------------------------------------------------------
int attention_tiles(const void* vctx, int batch) noexcept {
  const auto& c = *static_cast<const AttentionNode*>(vctx);
  return batch * c.heads * ceil_div(c.n, c.q_block);
}

void attention_tile(void* vctx, int tile, int worker, int) noexcept {
  const auto& c = *static_cast<const AttentionNode*>(vctx);
  const int qb = ceil_div(c.n, c.q_block);
  const int item = tile / (c.heads * qb);
  const int head = (tile / qb) % c.heads;
  const int block = tile % qb;
  const int width = c.heads * c.head_dim;
  const std::ptrdiff_t ld_qkv = 3 * width;
  const float* base = c.qkv + static_cast<std::ptrdiff_t>(item) * c.n * ld_qkv;
  kernels::AttentionParams p;
  p.n_q = c.n;
  p.n_kv = c.n;
  p.head_dim = c.head_dim;
  p.scale = c.scale;
  p.q = base + head * c.head_dim;
  p.ldq = ld_qkv;
  p.k = base + width + head * c.head_dim;
  p.ldk = ld_qkv;
  p.v = base + 2 * width + head * c.head_dim;
  p.ldv = ld_qkv;
  p.o = c.out + static_cast<std::ptrdiff_t>(item) * c.n * width + head * c.head_dim;
  p.ldo = width;
  const int q0 = block * c.q_block;
  const int q1 = std::min(c.n, q0 + c.q_block);
  c.table->attention(p, q0, q1, c.scratch + static_cast<std::size_t>(worker) * c.scratch_stride);
}

// ---- SetRowNode ----------------------------------------------------------------------------
int set_row_tiles(const void*, int batch) noexcept { return batch; }

void set_row_tile(void* vctx, int tile, int, int) noexcept {
  const auto& c = *static_cast<const SetRowNode*>(vctx);
  std::memcpy(c.dst + tile * c.item_stride, c.src,
              sizeof(float) * static_cast<std::size_t>(c.cols));
}

// ---- PatchifyNode --------------------------------------------------------------------------
int patchify_tiles(const void* vctx, int batch) noexcept {
  const auto& c = *static_cast<const PatchifyNode*>(vctx);
  const int rows = (c.height / c.patch) * (c.width / c.patch);
  return batch * ceil_div(rows, c.tile_rows);
}

void patchify_tile(void* vctx, int tile, int, int) noexcept {
  const auto& c = *static_cast<const PatchifyNode*>(vctx);
  const int rows = (c.height / c.patch) * (c.width / c.patch);
  const int per_item = ceil_div(rows, c.tile_rows);
  const int item = tile / per_item;
  const int r0 = (tile % per_item) * c.tile_rows;
  const int r1 = std::min(rows, r0 + c.tile_rows);
  const std::ptrdiff_t image_size = static_cast<std::ptrdiff_t>(c.channels) * c.height * c.width;
  const std::ptrdiff_t row_len = static_cast<std::ptrdiff_t>(c.channels) * c.patch * c.patch;
  kernels::patchify_f32(c.image + item * image_size, c.channels, c.height, c.width, c.patch,
                        c.rows + item * rows * row_len, r0, r1);
}

// ---- UnpatchifyNode ------------------------------------------------------------------------
int unpatchify_tiles(const void* vctx, int batch) noexcept {
  const auto& c = *static_cast<const UnpatchifyNode*>(vctx);
  return batch * c.grid_h;  // one tile per item and patch row
}

void unpatchify_tile(void* vctx, int tile, int, int) noexcept {
  const auto& c = *static_cast<const UnpatchifyNode*>(vctx);
  const int item = tile / c.grid_h;
  const int hi = tile % c.grid_h;
  const int p = c.patch;
  const int C = c.channels;
  const int H = c.grid_h * p;
  const int W = c.grid_w * p;
  float* img = c.image + static_cast<std::ptrdiff_t>(item) * C * H * W;
  const float* pred = c.pred + item * c.pred_item_stride;
  for (int wj = 0; wj < c.grid_w; ++wj) {
    const float* v = pred + static_cast<std::ptrdiff_t>(hi * c.grid_w + wj) * c.ld_pred;
    for (int py = 0; py < p; ++py) {
      for (int px = 0; px < p; ++px) {
        const float* e = v + (py * p + px) * C;
        for (int ch = 0; ch < C; ++ch) {
          img[(static_cast<std::ptrdiff_t>(ch) * H + hi * p + py) * W + wj * p + px] = e[ch];
        }
      }
    }
  }
}

}  // namespace

const NodeOps GemmNode::kOps = {gemm_tiles, gemm_tile};
const NodeOps PackANode::kOps = {pack_a_tiles, pack_a_tile};
const NodeOps LayerNormNode::kOps = {layer_norm_tiles, layer_norm_tile};
const NodeOps AttentionNode::kOps = {attention_tiles, attention_tile};
const NodeOps SetRowNode::kOps = {set_row_tiles, set_row_tile};
const NodeOps PatchifyNode::kOps = {patchify_tiles, patchify_tile};
const NodeOps UnpatchifyNode::kOps = {unpatchify_tiles, unpatchify_tile};

void choose_gemm_tiles(const kernels::KernelTable& t, int m, int n, int* tile_m, int* tile_n) {
  *tile_m = m <= kGemmMaxTileM ? m : (192 / t.gemm_mr) * t.gemm_mr;
  const int panels = ceil_div(n, t.gemm_nr);
  *tile_n = ceil_div(panels, 16) * t.gemm_nr;
}

void Graph::finalize(WorkerPool* pool, Placement placement, int max_batch) {
  pool_ = pool;
  placement_ = placement;
  max_batch_ = max_batch;
  for (std::size_t i = 0; i < nodes_.size(); ++i) times_[i] = NodeTime{nodes_[i].name.c_str(), 0};
}

void Graph::run_job_tile(void* vjob, int tile, int worker) noexcept {
  const Job& job = *static_cast<const Job*>(vjob);
  job.node->ops.run_tile(job.node->ctx, tile, worker, job.batch);
}

void Graph::run(int batch) noexcept {
  assert(pool_ != nullptr);
  assert(batch >= 1 && batch <= max_batch_);
  for (std::size_t i = 0; i < nodes_.size(); ++i) {
    const Node& node = nodes_[i];
    Job job{&node, batch};
    const int tiles = node.ops.tiles(node.ctx, batch);
    const std::int64_t t0 = timing_ ? now_ns() : 0;
    pool_->run(&Graph::run_job_tile, &job, tiles, placement_);
    if (timing_) times_[i].ns = now_ns() - t0;
  }
}

}  // namespace anomnovic::runtime
