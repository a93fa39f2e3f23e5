// clip_tower.cpp: the open_clip VisionTransformer graph. Node order per forward (batch B,
// T = grid^2 + 1 tokens, W = width, F = embed_dim):
//   patchify -> conv1 GEMM (no bias, + positional_embedding[1:]) into h rows 1..T-1 -> class
//   row (class_embedding + positional_embedding[0]) -> ln_pre h -> x
//   blocks: ln_1 -> in_proj GEMM -> attention -> out_proj GEMM (+x) -> ln_2 -> c_fc GEMM (act)
//           -> c_proj GEMM (+x)
//   ln_post x -> h (all tokens) -> per-item GEMM on row 0 with proj (x @ proj) -> L2 normalise
// The token GEMMs run on all B*T rows at once (A packed once per GEMM); attention tiles are
// (item, head, query block) with one query block for T <= 256.
#include "anomnovic/runtime/clip_tower.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "../src/json_config.hpp"
#include "vit_builder.hpp"

namespace anomnovic::runtime {
namespace {

using kernels::Activation;
using kernels::KernelTable;

std::size_t round_up16(std::size_t n) { return (n + 15) / 16 * 16; }

// ---- node kinds local to this model ------------------------------------------------------

// Copies `floats` floats per item from src to dst (debug taps). Tiles: one per item.
struct CopyItemsNode {
  static const NodeOps kOps;
  const float* src = nullptr;
  float* dst = nullptr;
  std::size_t floats = 0;  // per item; items are contiguous in both buffers
};
int copy_items_tiles(const void*, int batch) noexcept { return batch; }
void copy_items_tile(void* vctx, int tile, int, int) noexcept {
  const auto& c = *static_cast<const CopyItemsNode*>(vctx);
  const std::size_t off = c.floats * static_cast<std::size_t>(tile);
  std::memcpy(c.dst + off, c.src + off, sizeof(float) * c.floats);
}
const NodeOps CopyItemsNode::kOps = {copy_items_tiles, copy_items_tile};

// y[i] = x[i] / max(||x[i]||_2, 1e-12) per row (torch.nn.functional.normalize). The sum of
// squares is accumulated in double in index order, so a row's result does not depend on the
// batch. Tiles: one per item.
struct L2NormalizeNode {
  static const NodeOps kOps;
  const float* x = nullptr;
  float* y = nullptr;
  int cols = 0;
};
int l2_tiles(const void*, int batch) noexcept { return batch; }
void l2_tile(void* vctx, int tile, int, int) noexcept {
  const auto& c = *static_cast<const L2NormalizeNode*>(vctx);
  const float* x = c.x + static_cast<std::size_t>(tile) * c.cols;
  float* y = c.y + static_cast<std::size_t>(tile) * c.cols;
  double ss = 0.0;
  for (int j = 0; j < c.cols; ++j) ss += static_cast<double>(x[j]) * x[j];
  const double norm = std::max(std::sqrt(ss), 1e-12);
  const float inv = static_cast<float>(1.0 / norm);
  for (int j = 0; j < c.cols; ++j) y[j] = x[j] * inv;
}
const NodeOps L2NormalizeNode::kOps = {l2_tiles, l2_tile};

// ---- parameters -----------------------------------------------------------------------------

struct BlockOffsets {
  std::size_t ln1_w, ln1_b, qkv_w, qkv_b, out_w, out_b, ln2_w, ln2_b, fc_w, fc_b, proj_w, proj_b;
};

std::string block_prefix(int i) {
  return "visual.transformer.resblocks." + std::to_string(i) + ".";
}

BlockOffsets plan_block(vit::ParamLayout& L, const std::string& pre, int d, int mlp) {
  BlockOffsets b{};
  b.ln1_w = L.copy(pre + "ln_1.weight", {d});
  b.ln1_b = L.copy(pre + "ln_1.bias", {d});
  b.qkv_w = L.linear(pre + "attn.in_proj_weight", {3 * d, d}, 3 * d, d);
  b.qkv_b = L.copy(pre + "attn.in_proj_bias", {3 * d});
  b.out_w = L.linear(pre + "attn.out_proj.weight", {d, d}, d, d);
  b.out_b = L.copy(pre + "attn.out_proj.bias", {d});
  b.ln2_w = L.copy(pre + "ln_2.weight", {d});
  b.ln2_b = L.copy(pre + "ln_2.bias", {d});
  b.fc_w = L.linear(pre + "mlp.c_fc.weight", {mlp, d}, mlp, d);
  b.fc_b = L.copy(pre + "mlp.c_fc.bias", {mlp});
  b.proj_w = L.linear(pre + "mlp.c_proj.weight", {d, mlp}, d, mlp);
  b.proj_b = L.copy(pre + "mlp.c_proj.bias", {d});
  return b;
}

// One open_clip ResidualAttentionBlock: x += out_proj(attn(ln_1(x)));
// x += c_proj(act(c_fc(ln_2(x)))).
void add_block(vit::GraphBuilder& b, const std::string& name, const BlockOffsets& o, float* params,
               const vit::Work& wk, int d, int heads, int mlp, int q_block, Activation act) {
  auto P = [&](std::size_t off) { return params + off / sizeof(float); };
  b.layer_norm(name + ".ln_1", wk.x, wk.h, d, P(o.ln1_w), P(o.ln1_b));
  b.gemm(name + ".attn.in_proj", wk.h, d, P(o.qkv_w), P(o.qkv_b), wk.qkv, 3 * d, 3 * d, d,
         Activation::kNone, nullptr);
  b.attention(name + ".attn", wk, d, heads, q_block);
  b.gemm(name + ".attn.out_proj", wk.attn, d, P(o.out_w), P(o.out_b), wk.x, d, d, d,
         Activation::kNone, wk.x);
  b.layer_norm(name + ".ln_2", wk.x, wk.h, d, P(o.ln2_w), P(o.ln2_b));
  b.gemm(name + ".mlp.c_fc", wk.h, d, P(o.fc_w), P(o.fc_b), wk.mlp, mlp, mlp, d, act, nullptr);
  b.gemm(name + ".mlp.c_proj", wk.mlp, mlp, P(o.proj_w), P(o.proj_b), wk.x, d, d, mlp,
         Activation::kNone, wk.x);
}

// Reads an optional boolean; records an error in r if present and not a boolean.
bool optional_bool(json_config::Reader& r, const nlohmann::json& obj, const std::string& key,
                   const std::string& field, bool fallback) {
  if (!obj.contains(key)) return fallback;
  const nlohmann::json& v = obj.at(key);
  if (!v.is_boolean()) {
    if (r.ok()) r.fail(field, "expected true or false, got " + v.dump());
    return fallback;
  }
  return v.get<bool>();
}

}  // namespace

Expected<ClipTowerConfig> parse_clip_tower_config(const std::string& path) {
  auto root = json_config::read_object(path);
  if (!root) return root.error();
  const nlohmann::json& j = *root;
  json_config::Reader r(j, path);
  ClipTowerConfig c;
  r.reject_unknown("vision_cfg",
                   {"image_size", "patch_size", "width", "layers", "head_width", "mlp_ratio",
                    "ls_init_value", "patch_dropout", "attentional_pool", "pool_type",
                    "final_ln_after_pool", "no_ln_pre", "output_tokens", "timm_model_name"});
  c.image_size = r.get_int("vision_cfg.image_size", 1, 4096);
  c.patch_size = r.get_int("vision_cfg.patch_size", 1, 256);
  c.width = r.get_int("vision_cfg.width", 1, 16384);
  c.layers = r.get_int("vision_cfg.layers", 1, 256);
  c.embed_dim = r.get_int("embed_dim", 1, 16384);
  if (!r.ok()) return r.error();
  const nlohmann::json& v = j.at("vision_cfg");
  if (v.contains("head_width")) c.head_width = r.get_int("vision_cfg.head_width", 1, 16384);
  if (v.contains("mlp_ratio")) c.mlp_ratio = r.get_number("vision_cfg.mlp_ratio", 0.0625, 64.0);
  if (v.contains("patch_dropout")) (void)r.get_number("vision_cfg.patch_dropout", 0.0, 1.0);
  if (r.ok() && v.contains("ls_init_value") && !v.at("ls_init_value").is_null())
    r.fail("vision_cfg.ls_init_value",
           "LayerScale is not supported: expected null, got " + v.at("ls_init_value").dump());
  if (r.ok() && v.contains("timm_model_name") && !v.at("timm_model_name").is_null())
    r.fail("vision_cfg.timm_model_name",
           "timm towers are not supported: expected null, got " + v.at("timm_model_name").dump());
  for (const char* key : {"attentional_pool", "final_ln_after_pool", "no_ln_pre"}) {
    const std::string field = std::string("vision_cfg.") + key;
    if (r.ok() && optional_bool(r, v, key, field, false))
      r.fail(field, "only false is supported, got true");
  }
  (void)optional_bool(r, v, "output_tokens", "vision_cfg.output_tokens", false);
  for (const std::string obj : {"vision_cfg.", ""}) {
    if (!r.ok()) break;
    const nlohmann::json& o = obj.empty() ? j : v;
    if (o.contains("pool_type")) {
      const std::string pool = r.get_string(obj + "pool_type");
      if (r.ok() && pool != "tok")
        r.fail(obj + "pool_type", "only \"tok\" is supported, got \"" + pool + "\"");
    }
  }
  c.quick_gelu = optional_bool(r, j, "quick_gelu", "quick_gelu", false);
  if (j.contains("layer_norm_eps")) c.layer_norm_eps = r.get_number("layer_norm_eps", 1e-12, 1e-1);
  for (const char* key : {"mean", "std"}) {
    if (!j.contains(key) || !r.ok()) continue;
    const std::vector<double> vals = r.get_numbers(key, 3);
    if (!r.ok()) break;
    for (int i = 0; i < 3; ++i) {
      if (std::string(key) == "std" && !(vals[i] > 0)) r.fail(key, "entries must be > 0");
      (std::string(key) == "mean" ? c.input_mean : c.input_std)[i] = static_cast<float>(vals[i]);
    }
  }
  if (!r.ok()) return r.error();
  if (c.image_size % c.patch_size != 0) {
    r.fail("vision_cfg.patch_size", "image_size " + std::to_string(c.image_size) +
                                        " is not a multiple of patch_size " +
                                        std::to_string(c.patch_size));
  } else if (c.width % c.head_width != 0) {
    r.fail("vision_cfg.head_width", "width " + std::to_string(c.width) +
                                        " is not a multiple of head_width " +
                                        std::to_string(c.head_width));
  } else if (c.width * c.mlp_ratio != std::floor(c.width * c.mlp_ratio)) {
    r.fail("vision_cfg.mlp_ratio", "width * mlp_ratio must be an integer");
  }
  // Derived fields, when present, must agree with what the config implies.
  auto check_derived = [&](const char* key, int expected) {
    if (!r.ok() || !j.contains(key)) return;
    const int got = r.get_int(key, 0, 1 << 30);
    if (r.ok() && got != expected)
      r.fail(key, "expected " + std::to_string(expected) + " (from vision_cfg), got " +
                      std::to_string(got));
  };
  check_derived("heads", c.heads());
  check_derived("num_tokens", c.tokens());
  check_derived("mlp_width", c.mlp_width());
  if (r.ok() && j.contains("grid")) {
    const std::vector<double> g = r.get_numbers("grid", 2);
    if (r.ok() && (g[0] != c.grid() || g[1] != c.grid()))
      r.fail("grid", "expected [" + std::to_string(c.grid()) + ", " + std::to_string(c.grid()) +
                         "] (from vision_cfg)");
  }
  if (!r.ok()) return r.error();
  return c;
}

std::vector<TensorSpec> clip_tower_tensor_specs(const ClipTowerConfig& c) {
  const int d = c.width, T = c.tokens(), p = c.patch_size, mlp = c.mlp_width();
  std::vector<TensorSpec> s;
  s.push_back({"visual.class_embedding", {d}});
  s.push_back({"visual.positional_embedding", {T, d}});
  s.push_back({"visual.proj", {d, c.embed_dim}});
  s.push_back({"visual.conv1.weight", {d, 3, p, p}});
  s.push_back({"visual.ln_pre.weight", {d}});
  s.push_back({"visual.ln_pre.bias", {d}});
  for (int i = 0; i < c.layers; ++i) {
    const std::string pre = block_prefix(i);
    s.push_back({pre + "ln_1.weight", {d}});
    s.push_back({pre + "ln_1.bias", {d}});
    s.push_back({pre + "attn.in_proj_weight", {3 * d, d}});
    s.push_back({pre + "attn.in_proj_bias", {3 * d}});
    s.push_back({pre + "attn.out_proj.weight", {d, d}});
    s.push_back({pre + "attn.out_proj.bias", {d}});
    s.push_back({pre + "ln_2.weight", {d}});
    s.push_back({pre + "ln_2.bias", {d}});
    s.push_back({pre + "mlp.c_fc.weight", {mlp, d}});
    s.push_back({pre + "mlp.c_fc.bias", {mlp}});
    s.push_back({pre + "mlp.c_proj.weight", {d, mlp}});
    s.push_back({pre + "mlp.c_proj.bias", {d}});
  }
  s.push_back({"visual.ln_post.weight", {d}});
  s.push_back({"visual.ln_post.bias", {d}});
  return s;
}

std::size_t ClipTower::input_floats_per_item() const noexcept {
  return static_cast<std::size_t>(3) * config_.image_size * config_.image_size;
}

Expected<std::unique_ptr<ClipTower>> ClipTower::load(const std::string& dir, WorkerPool& pool,
                                                     const ClipTowerOptions& options) {
  auto config = parse_clip_tower_config(dir + "/config.json");
  if (!config) return config.error();
  auto weights = SafeTensors::open(dir + "/visual.safetensors");
  if (!weights) return weights.error();
  return build(*config, *weights, pool, options);
}

Expected<std::unique_ptr<ClipTower>> ClipTower::build(const ClipTowerConfig& c,
                                                      const SafeTensors& st, WorkerPool& pool,
                                                      const ClipTowerOptions& options) {
  if (!kernels::isa_supported(options.isa)) {
    return make_error(Status::kUnsupported, std::string("CLIP tower: ISA ") +
                                                kernels::to_string(options.isa) +
                                                " is not supported by this CPU");
  }
  if (options.max_batch < 1 || options.max_batch > 256) {
    return make_error(Status::kInvalidArgument, "CLIP tower: max_batch must be in [1, 256], got " +
                                                    std::to_string(options.max_batch));
  }
  const std::vector<TensorSpec> specs = clip_tower_tensor_specs(c);
  if (auto r = check_tensors(st, specs); !r) return r.error();

  const KernelTable& t = kernels::kernel_table(options.isa);
  const int d = c.width, T = c.tokens(), p = c.patch_size, F = c.embed_dim;
  const int G = c.grid(), NP = G * G, B = options.max_batch, mlp = c.mlp_width();
  const int patch_k = 3 * p * p;
  const Activation act = c.quick_gelu ? Activation::kQuickGelu : Activation::kGelu;

  // ---- parameters ----------------------------------------------------------------------
  vit::ParamLayout L(t);
  const std::size_t o_cls = L.copy("visual.class_embedding", {d});
  const std::size_t o_pos = L.copy("visual.positional_embedding", {T, d});
  const std::size_t o_conv = L.linear("visual.conv1.weight", {d, 3, p, p}, d, patch_k);
  const std::size_t o_pre_w = L.copy("visual.ln_pre.weight", {d});
  const std::size_t o_pre_b = L.copy("visual.ln_pre.bias", {d});
  std::vector<BlockOffsets> blocks;
  for (int i = 0; i < c.layers; ++i) blocks.push_back(plan_block(L, block_prefix(i), d, mlp));
  const std::size_t o_post_w = L.copy("visual.ln_post.weight", {d});
  const std::size_t o_post_b = L.copy("visual.ln_post.bias", {d});
  const std::size_t o_proj = L.matmul_nn("visual.proj", d, F);
  const std::size_t o_cls_row = L.extra(static_cast<std::size_t>(d));

  std::unique_ptr<ClipTower> m(new ClipTower());
  m->config_ = c;
  m->max_batch_ = B;
  if (auto r = m->params_.allocate(L.total_bytes()); !r) return r.error();
  float* params = m->params_.as<float>();
  if (auto r = vit::load_params(L, st, t, params); !r) return r.error();
  auto P_ = [&](std::size_t off) { return params + off / sizeof(float); };
  for (int i = 0; i < d; ++i) P_(o_cls_row)[i] = P_(o_cls)[i] + P_(o_pos)[i];

  // ---- activations -----------------------------------------------------------------------
  const int q_blocks = (T + 255) / 256;
  const int q_block = (T + q_blocks - 1) / q_blocks;
  std::size_t scratch_floats = 0;
  for (int k : {d, mlp, patch_k}) {
    scratch_floats = std::max(scratch_floats, t.gemm_scratch_floats(kGemmMaxTileM, k));
  }
  scratch_floats = std::max(scratch_floats, t.attention_scratch_floats(q_block, T, c.head_width));
  const std::size_t scratch_stride = round_up16(scratch_floats);
  const std::size_t BT = static_cast<std::size_t>(B) * T;

  ArenaPlan plan;
  const std::size_t a_in = plan.add<float>(B * m->input_floats_per_item());
  const std::size_t a_patch = plan.add<float>(static_cast<std::size_t>(B) * NP * patch_k);
  const std::size_t a_x = plan.add<float>(BT * d);
  const std::size_t a_h = plan.add<float>(BT * d);
  const std::size_t a_qkv = plan.add<float>(BT * 3 * d);
  const std::size_t a_attn = plan.add<float>(BT * d);
  const std::size_t a_mlp = plan.add<float>(BT * mlp);
  const std::size_t a_pooled = plan.add<float>(static_cast<std::size_t>(B) * F);
  const std::size_t a_out = plan.add<float>(static_cast<std::size_t>(B) * F);
  const std::size_t a_scratch = plan.add<float>(scratch_stride * pool.size());
  std::size_t packed_a_floats = 0;
  for (int k : {d, mlp}) {
    packed_a_floats = std::max(packed_a_floats, t.gemm_packed_a_floats(B * T, k));
  }
  const std::size_t a_packed_a = plan.add<float>(packed_a_floats);
  std::size_t a_tap_pre = 0, a_tap_blocks = 0;
  if (options.debug_taps) {
    a_tap_pre = plan.add<float>(BT * d);
    a_tap_blocks = plan.add<float>(BT * d * c.layers);
  }
  if (auto r = m->arena_.reserve(plan, options.arena_limit_bytes); !r) return r.error();
  Arena& A = m->arena_;
  m->input_ = A.at<float>(a_in);
  m->output_ = A.at<float>(a_out);
  m->x_ = A.at<float>(a_x);
  m->ln_post_ = A.at<float>(a_h);
  m->pooled_ = A.at<float>(a_pooled);
  if (options.debug_taps) {
    m->tap_ln_pre_ = A.at<float>(a_tap_pre);
    m->tap_blocks_ = A.at<float>(a_tap_blocks);
    m->block_tap_stride_ = BT * d;
  }

  Graph& g = m->graph_;
  vit::GraphBuilder b{
      t, g, A.at<float>(a_scratch), scratch_stride, static_cast<float>(c.layer_norm_eps),
      T, B, A.at<float>(a_packed_a)};
  auto tap = [&](const std::string& name, float* dst) {
    auto cp = std::make_unique<CopyItemsNode>();
    cp->src = A.at<float>(a_x);
    cp->dst = dst;
    cp->floats = static_cast<std::size_t>(T) * d;
    g.add_node(name, std::move(cp));
  };

  auto pf = std::make_unique<PatchifyNode>();
  pf->image = m->input_;
  pf->rows = A.at<float>(a_patch);
  pf->channels = 3;
  pf->height = c.image_size;
  pf->width = c.image_size;
  pf->patch = p;
  pf->tile_rows = std::max(1, NP / 7);
  g.add_node("patchify", std::move(pf));

  // conv1 (no bias) -> h rows 1..T-1 of each item, + positional_embedding[1:]
  b.item_gemm("conv1", NP, d, patch_k, A.at<float>(a_patch), patch_k, std::ptrdiff_t{NP} * patch_k,
              P_(o_conv), nullptr, P_(o_pos) + d, A.at<float>(a_h) + d, d, std::ptrdiff_t{T} * d);
  auto cls = std::make_unique<SetRowNode>();
  cls->src = P_(o_cls_row);
  cls->cols = d;
  cls->dst = A.at<float>(a_h);
  cls->item_stride = static_cast<std::ptrdiff_t>(T) * d;
  g.add_node("class_token", std::move(cls));
  b.layer_norm("ln_pre", A.at<float>(a_h), A.at<float>(a_x), d, P_(o_pre_w), P_(o_pre_b));
  if (options.debug_taps) tap("tap.ln_pre", m->tap_ln_pre_);

  vit::Work wk{A.at<float>(a_x), A.at<float>(a_h), A.at<float>(a_qkv), A.at<float>(a_attn),
               A.at<float>(a_mlp)};
  for (int i = 0; i < c.layers; ++i) {
    add_block(b, "resblocks." + std::to_string(i), blocks[i], params, wk, d, c.heads(), mlp,
              q_block, act);
    if (options.debug_taps) {
      tap("tap.block" + std::to_string(i), m->tap_blocks_ + m->block_tap_stride_ * i);
    }
  }
  b.layer_norm("ln_post", A.at<float>(a_x), A.at<float>(a_h), d, P_(o_post_w), P_(o_post_b));
  // pooled = ln_post(x)[:, 0] @ proj: one row per item, rows T*W apart.
  b.item_gemm("proj", 1, F, d, A.at<float>(a_h), d, std::ptrdiff_t{T} * d, P_(o_proj), nullptr,
              nullptr, m->pooled_, F, F);
  auto l2 = std::make_unique<L2NormalizeNode>();
  l2->x = m->pooled_;
  l2->y = m->output_;
  l2->cols = F;
  g.add_node("l2_normalize", std::move(l2));

  g.finalize(&pool, options.placement, B);
  return m;
}

}  // namespace anomnovic::runtime
