// vit_builder.hpp (internal): the pieces every ViT-style model graph is built from, shared by
// mae.cpp and clip_tower.cpp.
//
// - ParamLayout: plans one parameter buffer (raw copies, and GEMM weights packed into the
//   kernel's layout), then load_params() fills it from a checked safetensors file.
// - GraphBuilder: appends the reusable nodes (token GEMM with its shared A packing, per-item
//   GEMM, layer norm, multi-head self-attention) to a Graph, with the per-worker scratch and the
//   shared A-pack buffer planned by the model.
// Build-time code only: it allocates freely; the nodes it creates never do.
#pragma once

#include <cmath>
#include <cstddef>
#include <memory>
#include <string>
#include <vector>

#include "anomnovic/kernels/kernels.hpp"
#include "anomnovic/runtime/arena.hpp"
#include "anomnovic/runtime/graph.hpp"
#include "anomnovic/runtime/safetensors.hpp"

namespace anomnovic::runtime::vit {

struct ParamEntry {
  enum Kind { kCopy, kPackNt, kPackNn } kind;
  std::string name;
  std::vector<std::int64_t> shape;
  int n = 0;  // GEMM: output features
  int k = 0;  // GEMM: input features
  std::size_t offset = 0;
};

class ParamLayout {
 public:
  explicit ParamLayout(const kernels::KernelTable& t) : table_(t) {}
  // A tensor copied as it is (biases, norms, tokens, positional tables).
  std::size_t copy(const std::string& name, std::vector<std::int64_t> shape) {
    std::size_t count = 1;
    for (auto d : shape) count *= static_cast<std::size_t>(d);
    return add({ParamEntry::kCopy, name, std::move(shape), 0, 0, plan_.add<float>(count)});
  }
  // nn.Linear layout [n, k], packed for x W^T (also a patch conv weight [n, c, p, p], which
  // is row-major [n, c*p*p] in patchify's (c, ky, kx) order).
  std::size_t linear(const std::string& name, std::vector<std::int64_t> shape, int n, int k) {
    return add({ParamEntry::kPackNt, name, std::move(shape), n, k,
                plan_.add<float>(table_.gemm_packed_floats(n, k))});
  }
  // A [k, n] matrix used as x @ B.
  std::size_t matmul_nn(const std::string& name, int k, int n) {
    return add({ParamEntry::kPackNn,
                name,
                {k, n},
                n,
                k,
                plan_.add<float>(table_.gemm_packed_floats(n, k))});
  }
  // Room for values the model derives at build time.
  std::size_t extra(std::size_t floats) { return plan_.add<float>(floats); }
  const std::vector<ParamEntry>& entries() const { return entries_; }
  std::size_t total_bytes() const { return plan_.total_bytes(); }

 private:
  std::size_t add(ParamEntry e) {
    entries_.push_back(e);
    return e.offset;
  }
  const kernels::KernelTable& table_;
  ArenaPlan plan_;
  std::vector<ParamEntry> entries_;
};

// Reads every planned tensor (shape-checked, converted to f32) into `params` and packs the
// GEMM weights.
inline Result load_params(const ParamLayout& layout, const SafeTensors& st,
                          const kernels::KernelTable& t, float* params) {
  std::vector<float> tmp;
  for (const ParamEntry& e : layout.entries()) {
    std::size_t count = 1;
    for (auto dim : e.shape) count *= static_cast<std::size_t>(dim);
    float* dst = params + e.offset / sizeof(float);
    if (e.kind == ParamEntry::kCopy) {
      if (auto r = st.read_f32(e.name, e.shape, dst); !r) return r;
      continue;
    }
    tmp.resize(count);
    if (auto r = st.read_f32(e.name, e.shape, tmp.data()); !r) return r;
    if (e.kind == ParamEntry::kPackNt) {
      t.gemm_pack_nt(tmp.data(), e.n, e.k, e.k, dst);
    } else {
      t.gemm_pack_nn(tmp.data(), e.k, e.n, e.n, dst);
    }
  }
  return {};
}

// Activation buffers of a stack of transformer blocks (sized for the widest block).
struct Work {
  float* x;     // residual stream [B*T, d]
  float* h;     // normed [B*T, d]
  float* qkv;   // [B*T, 3d]
  float* attn;  // [B*T, d]
  float* mlp;   // [B*T, mlp]
};

struct GraphBuilder {
  const kernels::KernelTable& t;
  Graph& g;
  float* scratch;  // per-worker scratch, worker w at scratch + w * scratch_stride
  std::size_t scratch_stride;
  float eps;   // layer norm
  int tokens;  // rows per item
  int max_batch;
  float* packed_a;  // shared A-pack buffer, sized for the largest token GEMM

  // The fields every GEMM node shares: operands, epilogue inputs, scratch.
  std::unique_ptr<GemmNode> new_gemm(int m, int n, int k, const float* a, int lda, const float* w,
                                     const float* bias, const float* residual, float* c,
                                     int ldc) const {
    auto node = std::make_unique<GemmNode>();
    node->table = &t;
    node->p.m = m;
    node->p.n = n;
    node->p.k = k;
    node->p.a = a;
    node->p.lda = lda;
    node->p.packed_b = w;
    node->p.bias = bias;
    node->p.residual = residual;
    node->p.ldr = residual != nullptr ? ldc : 0;
    node->p.c = c;
    node->p.ldc = ldc;
    node->scratch = scratch;
    node->scratch_stride = scratch_stride;
    return node;
  }

  // c = act(a W^T + bias) + residual over all items' tokens at once (rows scale with the
  // batch); A is packed once by a PackANode and shared by the GEMM's column tiles.
  void gemm(const std::string& name, const float* a, int lda, const float* w, const float* bias,
            float* c, int ldc, int n, int k, kernels::Activation act, const float* residual) {
    auto pack = std::make_unique<PackANode>();
    pack->table = &t;
    pack->a = a;
    pack->lda = lda;
    pack->rows_per_item = tokens;
    pack->k = k;
    pack->packed = packed_a;
    g.add_node(name + ".pack_a", std::move(pack));
    auto node = new_gemm(tokens, n, k, a, lda, w, bias, residual, c, ldc);
    node->p.packed_a = packed_a;
    node->p.act = act;
    node->rows_scale_with_batch = true;
    choose_gemm_tiles(t, tokens * max_batch, n, &node->tile_m, &node->tile_n);
    g.add_node(name, std::move(node));
  }

  // A GEMM applied to each item separately (m rows per item, A rows lda apart, items
  // a_item_stride apart): for row offsets inside an item (skipping a class row) and a
  // residual shared by all items (positional tables).
  void item_gemm(const std::string& name, int m, int n, int k, const float* a, int lda,
                 std::ptrdiff_t a_item_stride, const float* w, const float* bias,
                 const float* shared_residual, float* c, int ldc, std::ptrdiff_t c_item_stride) {
    auto node = new_gemm(m, n, k, a, lda, w, bias, shared_residual, c, ldc);
    node->rows_scale_with_batch = false;
    node->a_item_stride = a_item_stride;
    node->c_item_stride = c_item_stride;
    node->residual_item_stride = 0;
    choose_gemm_tiles(t, m, n, &node->tile_m, &node->tile_n);
    g.add_node(name, std::move(node));
  }

  void layer_norm(const std::string& name, const float* x, float* y, int d, const float* w,
                  const float* b) {
    auto node = std::make_unique<LayerNormNode>();
    node->table = &t;
    node->x = x;
    node->ldx = d;
    node->y = y;
    node->ldy = d;
    node->rows_per_item = tokens;
    node->cols = d;
    node->gamma = w;
    node->beta = b;
    node->eps = eps;
    node->tile_rows = 16;
    g.add_node(name, std::move(node));
  }

  // Self-attention over wk.qkv ([B*T, 3d], q | k | v, heads contiguous) into wk.attn.
  void attention(const std::string& name, const Work& wk, int d, int heads, int q_block) {
    auto at = std::make_unique<AttentionNode>();
    at->table = &t;
    at->qkv = wk.qkv;
    at->out = wk.attn;
    at->n = tokens;
    at->heads = heads;
    at->head_dim = d / heads;
    at->q_block = q_block;
    at->scale = static_cast<float>(1.0 / std::sqrt(static_cast<double>(d / heads)));
    at->scratch = scratch;
    at->scratch_stride = scratch_stride;
    g.add_node(name, std::move(at));
  }
};

}  // namespace anomnovic::runtime::vit
