// clip_tower.cpp: the open_clip VisionTransformer graph and the timm SigLIP variant. Node order
// per forward (batch B,
// T = grid^2 + 1 tokens, W = width, F = embed_dim):
//   patchify -> conv1 GEMM (no bias, + positional_embedding[1:]) into h rows 1..T-1 -> class
//   row (class_embedding + positional_embedding[0]) -> ln_pre h -> x
//   blocks: ln_1 -> in_proj GEMM -> attention -> out_proj GEMM (+x) -> ln_2 -> c_fc GEMM (act)
//           -> c_proj GEMM (+x)
//   ln_post x -> h (all tokens) -> per-item GEMM on row 0 with proj (x @ proj) -> L2 normalise
// timm MAP (kTimmMap, T = grid^2): patchify -> patch_embed GEMM (bias, + pos_embed) into x ->
//   the same blocks -> norm x -> h -> attn_pool.kv GEMM on all tokens -> latent attention (the
//   query q(latent) is precomputed at build) -> proj, norm, fc1 (GELU), fc2 (+ proj output) on
//   one row per item -> L2 normalise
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

// The per-block tensor names of the two layouts, in BlockOffsets order (weight, bias pairs).
struct BlockNames {
  const char* ln1;
  const char* qkv_w;
  const char* qkv_b;
  const char* out;
  const char* ln2;
  const char* fc;
  const char* proj;
};
constexpr BlockNames kOpenClipBlock{
    "ln_1",     "attn.in_proj_weight", "attn.in_proj_bias", "attn.out_proj", "ln_2",
    "mlp.c_fc", "mlp.c_proj"};
constexpr BlockNames kTimmBlock{"norm1", "attn.qkv.weight", "attn.qkv.bias", "attn.proj",
                                "norm2", "mlp.fc1",         "mlp.fc2"};

const char* const kTimmPrefix = "visual.trunk.";

std::string block_prefix(const ClipTowerConfig& c, int i) {
  if (c.arch == ClipTowerArch::kTimmMap)
    return std::string(kTimmPrefix) + "blocks." + std::to_string(i) + ".";
  return "visual.transformer.resblocks." + std::to_string(i) + ".";
}

const BlockNames& block_names(const ClipTowerConfig& c) {
  return c.arch == ClipTowerArch::kTimmMap ? kTimmBlock : kOpenClipBlock;
}

BlockOffsets plan_block(vit::ParamLayout& L, const std::string& pre, const BlockNames& nm, int d,
                        int mlp) {
  auto n = [&](const char* base, const char* leaf) { return pre + base + leaf; };
  BlockOffsets b{};
  b.ln1_w = L.copy(n(nm.ln1, ".weight"), {d});
  b.ln1_b = L.copy(n(nm.ln1, ".bias"), {d});
  b.qkv_w = L.linear(pre + nm.qkv_w, {3 * d, d}, 3 * d, d);
  b.qkv_b = L.copy(pre + nm.qkv_b, {3 * d});
  b.out_w = L.linear(n(nm.out, ".weight"), {d, d}, d, d);
  b.out_b = L.copy(n(nm.out, ".bias"), {d});
  b.ln2_w = L.copy(n(nm.ln2, ".weight"), {d});
  b.ln2_b = L.copy(n(nm.ln2, ".bias"), {d});
  b.fc_w = L.linear(n(nm.fc, ".weight"), {mlp, d}, mlp, d);
  b.fc_b = L.copy(n(nm.fc, ".bias"), {mlp});
  b.proj_w = L.linear(n(nm.proj, ".weight"), {d, mlp}, d, mlp);
  b.proj_b = L.copy(n(nm.proj, ".bias"), {d});
  return b;
}

// attn_pool's cross-attention of one constant latent query (q already projected, [W], heads
// contiguous) over the item's tokens: kv rows [T][2W] = k | v (timm's reshape(B, N, 2, heads,
// head_dim)). out[item][W]. Softmax in double. Tiles: (item, head).
struct LatentAttentionNode {
  static const NodeOps kOps;
  const float* q = nullptr;
  const float* kv = nullptr;
  float* out = nullptr;
  int tokens = 0;
  int heads = 0;
  int head_dim = 0;
  double scale = 1.0;
};
constexpr int kLatentMaxTokens = 4096;
constexpr int kLatentMaxHeadDim = 512;
int latent_tiles(const void* vctx, int batch) noexcept {
  return batch * static_cast<const LatentAttentionNode*>(vctx)->heads;
}
void latent_tile(void* vctx, int tile, int, int) noexcept {
  const auto& c = *static_cast<const LatentAttentionNode*>(vctx);
  const int item = tile / c.heads, head = tile % c.heads, hd = c.head_dim;
  const int w = c.heads * hd;
  const float* q = c.q + static_cast<std::size_t>(head) * hd;
  const float* kv = c.kv + static_cast<std::size_t>(item) * c.tokens * 2 * w;
  double scores[kLatentMaxTokens];
  double mx = -INFINITY;
  for (int t = 0; t < c.tokens; ++t) {
    const float* k = kv + static_cast<std::size_t>(t) * 2 * w + static_cast<std::size_t>(head) * hd;
    double dot = 0.0;
    for (int i = 0; i < hd; ++i) dot += static_cast<double>(q[i]) * k[i];
    scores[t] = dot * c.scale;
    mx = std::max(mx, scores[t]);
  }
  double acc[kLatentMaxHeadDim] = {};
  double sum = 0.0;
  for (int t = 0; t < c.tokens; ++t) {
    const double p = std::exp(scores[t] - mx);
    sum += p;
    const float* v =
        kv + static_cast<std::size_t>(t) * 2 * w + w + static_cast<std::size_t>(head) * hd;
    for (int i = 0; i < hd; ++i) acc[i] += p * v[i];
  }
  float* o = c.out + static_cast<std::size_t>(item) * w + static_cast<std::size_t>(head) * hd;
  for (int i = 0; i < hd; ++i) o[i] = static_cast<float>(acc[i] / sum);
}
const NodeOps LatentAttentionNode::kOps = {latent_tiles, latent_tile};

// One pre-norm block (open_clip ResidualAttentionBlock or timm Block: the same math; nodes are
// named the open_clip way): x += out_proj(attn(ln_1(x))); x += c_proj(act(c_fc(ln_2(x)))).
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
  r.reject_unknown(
      "vision_cfg",
      {"image_size", "patch_size", "width", "layers", "head_width", "mlp_ratio", "ls_init_value",
       "patch_dropout", "attentional_pool", "pool_type", "final_ln_after_pool", "no_ln_pre",
       "output_tokens", "timm_model_name", "timm_pool", "timm_proj", "timm_model_pretrained"});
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
  // A timm trunk: only the SigLIP layout (MAP head, no projection) is supported.
  if (r.ok() && v.contains("timm_model_name") && !v.at("timm_model_name").is_null()) {
    (void)r.get_string("vision_cfg.timm_model_name");
    c.arch = ClipTowerArch::kTimmMap;
    c.layer_norm_eps = 1e-6;
    c.input_mean = {0.5f, 0.5f, 0.5f};
    c.input_std = {0.5f, 0.5f, 0.5f};
    const char* need[][2] = {{"timm_pool", "map"}, {"timm_proj", "none"}};
    for (const auto& kv : need) {
      const std::string field = std::string("vision_cfg.") + kv[0];
      if (!r.ok()) break;
      if (!v.contains(kv[0])) {
        r.fail(field, std::string("required with timm_model_name: expected \"") + kv[1] + "\"");
        break;
      }
      const std::string got = r.get_string(field);
      if (r.ok() && got != kv[1])
        r.fail(field, std::string("only \"") + kv[1] + "\" is supported, got \"" + got + "\"");
    }
    (void)optional_bool(r, v, "timm_model_pretrained", "vision_cfg.timm_model_pretrained", false);
    for (const char* key : {"attentional_pool", "final_ln_after_pool", "no_ln_pre", "pool_type"}) {
      if (r.ok() && v.contains(key))
        r.fail(std::string("vision_cfg.") + key,
               "an open_clip VisionTransformer option; not allowed with timm_model_name");
    }
    if (r.ok() && j.contains("quick_gelu") &&
        optional_bool(r, j, "quick_gelu", "quick_gelu", false))
      r.fail("quick_gelu", "timm towers use exact GELU: expected false, got true");
  } else {
    for (const char* key : {"timm_pool", "timm_proj", "timm_model_pretrained"}) {
      if (r.ok() && v.contains(key))
        r.fail(std::string("vision_cfg.") + key, "only allowed with a timm_model_name");
    }
  }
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
      const char* want = c.arch == ClipTowerArch::kTimmMap ? "map" : "tok";
      if (r.ok() && pool != want)
        r.fail(obj + "pool_type",
               std::string("expected \"") + want + "\" for this tower, got \"" + pool + "\"");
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
  } else if (c.mlp_width() < 1) {
    r.fail("vision_cfg.mlp_ratio", "int(width * mlp_ratio) must be at least 1");
  } else if (c.arch == ClipTowerArch::kTimmMap && c.embed_dim != c.width) {
    r.fail("embed_dim", "a timm MAP tower has no projection: expected the width " +
                            std::to_string(c.width) + ", got " + std::to_string(c.embed_dim));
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
  const bool timm = c.arch == ClipTowerArch::kTimmMap;
  const std::string tp = kTimmPrefix;
  std::vector<TensorSpec> s;
  if (timm) {
    s.push_back({tp + "pos_embed", {1, T, d}});
    s.push_back({tp + "patch_embed.proj.weight", {d, 3, p, p}});
    s.push_back({tp + "patch_embed.proj.bias", {d}});
  } else {
    s.push_back({"visual.class_embedding", {d}});
    s.push_back({"visual.positional_embedding", {T, d}});
    s.push_back({"visual.proj", {d, c.embed_dim}});
    s.push_back({"visual.conv1.weight", {d, 3, p, p}});
    s.push_back({"visual.ln_pre.weight", {d}});
    s.push_back({"visual.ln_pre.bias", {d}});
  }
  const BlockNames& nm = block_names(c);
  for (int i = 0; i < c.layers; ++i) {
    const std::string pre = block_prefix(c, i);
    auto wb = [&](const char* base, std::vector<std::int64_t> w, std::int64_t b) {
      s.push_back({pre + base + ".weight", std::move(w)});
      s.push_back({pre + base + ".bias", {b}});
    };
    wb(nm.ln1, {d}, d);
    s.push_back({pre + nm.qkv_w, {3 * d, d}});
    s.push_back({pre + nm.qkv_b, {3 * d}});
    wb(nm.out, {d, d}, d);
    wb(nm.ln2, {d}, d);
    wb(nm.fc, {mlp, d}, mlp);
    wb(nm.proj, {d, mlp}, d);
  }
  if (timm) {
    const std::string ap = tp + "attn_pool.";
    s.push_back({tp + "norm.weight", {d}});
    s.push_back({tp + "norm.bias", {d}});
    s.push_back({ap + "latent", {1, 1, d}});
    s.push_back({ap + "q.weight", {d, d}});
    s.push_back({ap + "q.bias", {d}});
    s.push_back({ap + "kv.weight", {2 * d, d}});
    s.push_back({ap + "kv.bias", {2 * d}});
    s.push_back({ap + "proj.weight", {d, d}});
    s.push_back({ap + "proj.bias", {d}});
    s.push_back({ap + "norm.weight", {d}});
    s.push_back({ap + "norm.bias", {d}});
    s.push_back({ap + "mlp.fc1.weight", {mlp, d}});
    s.push_back({ap + "mlp.fc1.bias", {mlp}});
    s.push_back({ap + "mlp.fc2.weight", {d, mlp}});
    s.push_back({ap + "mlp.fc2.bias", {d}});
  } else {
    s.push_back({"visual.ln_post.weight", {d}});
    s.push_back({"visual.ln_post.bias", {d}});
  }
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
  const bool timm = c.arch == ClipTowerArch::kTimmMap;
  if (timm && (c.tokens() > kLatentMaxTokens || c.head_width > kLatentMaxHeadDim)) {
    return make_error(Status::kUnsupported,
                      "CLIP tower: the MAP head supports at most " +
                          std::to_string(kLatentMaxTokens) + " tokens and head_width " +
                          std::to_string(kLatentMaxHeadDim) + ", got " +
                          std::to_string(c.tokens()) + " and " + std::to_string(c.head_width));
  }
  const std::vector<TensorSpec> specs = clip_tower_tensor_specs(c);
  if (auto r = check_tensors(st, specs); !r) return r.error();

  const KernelTable& t = kernels::kernel_table(options.isa);
  const int d = c.width, T = c.tokens(), p = c.patch_size, F = c.embed_dim;
  const int G = c.grid(), NP = G * G, B = options.max_batch, mlp = c.mlp_width();
  const int patch_k = 3 * p * p;
  const Activation act = c.quick_gelu ? Activation::kQuickGelu : Activation::kGelu;
  const std::string tp = kTimmPrefix, ap = tp + "attn_pool.";

  // ---- parameters ----------------------------------------------------------------------
  vit::ParamLayout L(t);
  std::size_t o_cls = 0, o_pos = 0, o_conv = 0, o_conv_b = 0, o_pre_w = 0, o_pre_b = 0;
  if (timm) {
    o_pos = L.copy(tp + "pos_embed", {1, T, d});
    o_conv = L.linear(tp + "patch_embed.proj.weight", {d, 3, p, p}, d, patch_k);
    o_conv_b = L.copy(tp + "patch_embed.proj.bias", {d});
  } else {
    o_cls = L.copy("visual.class_embedding", {d});
    o_pos = L.copy("visual.positional_embedding", {T, d});
    o_conv = L.linear("visual.conv1.weight", {d, 3, p, p}, d, patch_k);
    o_pre_w = L.copy("visual.ln_pre.weight", {d});
    o_pre_b = L.copy("visual.ln_pre.bias", {d});
  }
  std::vector<BlockOffsets> blocks;
  for (int i = 0; i < c.layers; ++i)
    blocks.push_back(plan_block(L, block_prefix(c, i), block_names(c), d, mlp));
  // open_clip: ln_post, proj, the class row. timm: norm and the attn_pool head, whose query
  // q(latent) does not depend on the input and is computed here once.
  std::size_t o_post_w = 0, o_post_b = 0, o_proj = 0, o_cls_row = 0;
  std::size_t o_lat = 0, o_q_w = 0, o_q_b = 0, o_kv_w = 0, o_kv_b = 0, o_ap_w = 0, o_ap_b = 0,
              o_apn_w = 0, o_apn_b = 0, o_fc1_w = 0, o_fc1_b = 0, o_fc2_w = 0, o_fc2_b = 0,
              o_q_lat = 0;
  if (timm) {
    o_post_w = L.copy(tp + "norm.weight", {d});
    o_post_b = L.copy(tp + "norm.bias", {d});
    o_lat = L.copy(ap + "latent", {1, 1, d});
    o_q_w = L.copy(ap + "q.weight", {d, d});
    o_q_b = L.copy(ap + "q.bias", {d});
    o_kv_w = L.linear(ap + "kv.weight", {2 * d, d}, 2 * d, d);
    o_kv_b = L.copy(ap + "kv.bias", {2 * d});
    o_ap_w = L.linear(ap + "proj.weight", {d, d}, d, d);
    o_ap_b = L.copy(ap + "proj.bias", {d});
    o_apn_w = L.copy(ap + "norm.weight", {d});
    o_apn_b = L.copy(ap + "norm.bias", {d});
    o_fc1_w = L.linear(ap + "mlp.fc1.weight", {mlp, d}, mlp, d);
    o_fc1_b = L.copy(ap + "mlp.fc1.bias", {mlp});
    o_fc2_w = L.linear(ap + "mlp.fc2.weight", {d, mlp}, d, mlp);
    o_fc2_b = L.copy(ap + "mlp.fc2.bias", {d});
    o_q_lat = L.extra(static_cast<std::size_t>(d));
  } else {
    o_post_w = L.copy("visual.ln_post.weight", {d});
    o_post_b = L.copy("visual.ln_post.bias", {d});
    o_proj = L.matmul_nn("visual.proj", d, F);
    o_cls_row = L.extra(static_cast<std::size_t>(d));
  }

  std::unique_ptr<ClipTower> m(new ClipTower());
  m->config_ = c;
  m->max_batch_ = B;
  if (auto r = m->params_.allocate(L.total_bytes()); !r) return r.error();
  float* params = m->params_.as<float>();
  if (auto r = vit::load_params(L, st, t, params); !r) return r.error();
  auto P_ = [&](std::size_t off) { return params + off / sizeof(float); };
  if (timm) {
    // q = latent @ q.weight^T + q.bias (sum in double).
    const float* w = P_(o_q_w);
    const float* lat = P_(o_lat);
    for (int i = 0; i < d; ++i) {
      double acc = P_(o_q_b)[i];
      for (int k = 0; k < d; ++k)
        acc += static_cast<double>(w[static_cast<std::size_t>(i) * d + k]) * lat[k];
      P_(o_q_lat)[i] = static_cast<float>(acc);
    }
  } else {
    for (int i = 0; i < d; ++i) P_(o_cls_row)[i] = P_(o_cls)[i] + P_(o_pos)[i];
  }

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
  std::size_t a_pool_o = 0, a_pool_n = 0;
  if (timm) {  // attn_pool's proj output and its norm, [B][W]
    a_pool_o = plan.add<float>(static_cast<std::size_t>(B) * d);
    a_pool_n = plan.add<float>(static_cast<std::size_t>(B) * d);
  }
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

  if (timm) {
    // patch_embed.proj (with bias) + pos_embed -> x (no class token, no ln_pre)
    b.item_gemm("patch_embed", NP, d, patch_k, A.at<float>(a_patch), patch_k,
                std::ptrdiff_t{NP} * patch_k, P_(o_conv), P_(o_conv_b), P_(o_pos), A.at<float>(a_x),
                d, std::ptrdiff_t{T} * d);
  } else {
    // conv1 (no bias) -> h rows 1..T-1 of each item, + positional_embedding[1:]
    b.item_gemm("conv1", NP, d, patch_k, A.at<float>(a_patch), patch_k,
                std::ptrdiff_t{NP} * patch_k, P_(o_conv), nullptr, P_(o_pos) + d,
                A.at<float>(a_h) + d, d, std::ptrdiff_t{T} * d);
    auto cls = std::make_unique<SetRowNode>();
    cls->src = P_(o_cls_row);
    cls->cols = d;
    cls->dst = A.at<float>(a_h);
    cls->item_stride = static_cast<std::ptrdiff_t>(T) * d;
    g.add_node("class_token", std::move(cls));
    b.layer_norm("ln_pre", A.at<float>(a_h), A.at<float>(a_x), d, P_(o_pre_w), P_(o_pre_b));
  }
  if (options.debug_taps) tap("tap.ln_pre", m->tap_ln_pre_);

  vit::Work wk{A.at<float>(a_x), A.at<float>(a_h), A.at<float>(a_qkv), A.at<float>(a_attn),
               A.at<float>(a_mlp)};
  for (int i = 0; i < c.layers; ++i) {
    add_block(b, (timm ? "blocks." : "resblocks.") + std::to_string(i), blocks[i], params, wk, d,
              c.heads(), mlp, q_block, act);
    if (options.debug_taps) {
      tap("tap.block" + std::to_string(i), m->tap_blocks_ + m->block_tap_stride_ * i);
    }
  }
  b.layer_norm(timm ? "norm" : "ln_post", A.at<float>(a_x), A.at<float>(a_h), d, P_(o_post_w),
               P_(o_post_b));
  if (timm) {
    // attn_pool: kv of all tokens (into the qkv buffer, rows 2W wide), the latent query's
    // attention, then proj / norm / mlp on one row per item.
    float* kv = A.at<float>(a_qkv);
    b.gemm("attn_pool.kv", A.at<float>(a_h), d, P_(o_kv_w), P_(o_kv_b), kv, 2 * d, 2 * d, d,
           Activation::kNone, nullptr);
    auto la = std::make_unique<LatentAttentionNode>();
    la->q = P_(o_q_lat);
    la->kv = kv;
    la->out = A.at<float>(a_attn);
    la->tokens = T;
    la->heads = c.heads();
    la->head_dim = c.head_width;
    la->scale = 1.0 / std::sqrt(static_cast<double>(c.head_width));
    g.add_node("attn_pool.attn", std::move(la));
    vit::GraphBuilder b1 = b;  // one row per item
    b1.tokens = 1;
    float* po = A.at<float>(a_pool_o);
    float* pn = A.at<float>(a_pool_n);
    b1.gemm("attn_pool.proj", A.at<float>(a_attn), d, P_(o_ap_w), P_(o_ap_b), po, d, d, d,
            Activation::kNone, nullptr);
    b1.layer_norm("attn_pool.norm", po, pn, d, P_(o_apn_w), P_(o_apn_b));
    b1.gemm("attn_pool.mlp.fc1", pn, d, P_(o_fc1_w), P_(o_fc1_b), A.at<float>(a_mlp), mlp, mlp, d,
            Activation::kGelu, nullptr);
    b1.gemm("attn_pool.mlp.fc2", A.at<float>(a_mlp), mlp, P_(o_fc2_w), P_(o_fc2_b), m->pooled_, d,
            d, mlp, Activation::kNone, po);
  } else {
    // pooled = ln_post(x)[:, 0] @ proj: one row per item, rows T*W apart.
    b.item_gemm("proj", 1, F, d, A.at<float>(a_h), d, std::ptrdiff_t{T} * d, P_(o_proj), nullptr,
                nullptr, m->pooled_, F, F);
  }
  auto l2 = std::make_unique<L2NormalizeNode>();
  l2->x = m->pooled_;
  l2->y = m->output_;
  l2->cols = F;
  g.add_node("l2_normalize", std::move(l2));

  g.finalize(&pool, options.placement, B);
  return m;
}

}  // namespace anomnovic::runtime
