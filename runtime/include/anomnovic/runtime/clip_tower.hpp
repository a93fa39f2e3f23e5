// clip_tower.hpp: the open_clip VisionTransformer image tower (models.md §2.1) as a graph on
// our kernels: the CLIP embedding of B preprocessed crops in one graph run.
//
//   auto model = ClipTower::load(dir, *pool, {.isa = best_isa(), .max_batch = 8});
//   std::memcpy((*model)->input(), normalized_chw, ...);   // [batch][3][S][S]
//   (*model)->run(batch);                                   // no allocation, lock or throw
//   const float* emb = (*model)->output();                  // [batch][embed_dim], unit L2
//
// Two architectures, chosen by config.json (ClipTowerArch):
// kOpenClip (open_clip v2.23.0 VisionTransformer, pool_type "tok", no attentional pool):
//   conv1 (k = s = patch, no bias) -> [grid^2, W]; prepend class_embedding; + positional
//   embedding; ln_pre; `layers` pre-norm blocks x += out_proj(MHA(ln_1(x))),
//   x += c_proj(act(c_fc(ln_2(x)))) with act = QuickGELU or exact GELU; ln_post over all
//   tokens; pooled = ln_post(x)[token 0] @ proj; output = pooled / max(||pooled||, 1e-12).
// kTimmMap (timm VisionTransformer with the MAP head, as open_clip's TimmModel wraps it for
//   SigLIP, models.md §2.2): patch_embed.proj (conv WITH bias) -> [grid^2, W], no class token;
//   + pos_embed; timm Blocks x += attn.proj(MHA(norm1(x))), x += mlp.fc2(gelu(mlp.fc1(norm2(x))))
//   (exact GELU, timm's nn.GELU); final norm; attn_pool: o = proj(MHA(q(latent), kv(x)));
//   pooled = o + mlp.fc2(gelu(mlp.fc1(norm(o)))); no projection (embed_dim = W); output =
//   pooled / max(||pooled||, 1e-12).
//
// Model directory: dir/config.json (schema in docs/clip_tower.md; for kOpenClip it is the
// schema of the clip-vit fixtures' config.json) + dir/visual.safetensors with open_clip's
// state-dict names (`visual.conv1.weight`, ..., `visual.proj` [W, F]; timm towers
// `visual.trunk.*`). Every name, shape and dtype is checked against the config before
// anything is packed; extra tensors are errors.
#pragma once

#include <array>
#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/runtime/arena.hpp"
#include "anomnovic/runtime/graph.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/runtime/status.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::runtime {

enum class ClipTowerArch {
  kOpenClip,  // open_clip VisionTransformer (class token, ln_pre, ln_post, proj)
  kTimmMap,   // timm VisionTransformer trunk + MAP attention pool (SigLIP), `visual.trunk.*`
};

struct ClipTowerConfig {
  ClipTowerArch arch = ClipTowerArch::kOpenClip;
  int image_size = 224;
  int patch_size = 16;
  int width = 768;
  int layers = 12;
  int head_width = 64;
  double mlp_ratio = 4.0;
  int embed_dim = 512;
  bool quick_gelu = false;
  double layer_norm_eps = 1e-5;
  std::array<float, 3> input_mean{0.48145466f, 0.4578275f, 0.40821073f};
  std::array<float, 3> input_std{0.26862954f, 0.26130258f, 0.27577711f};

  int grid() const noexcept { return image_size / patch_size; }
  bool class_token() const noexcept { return arch == ClipTowerArch::kOpenClip; }
  int tokens() const noexcept { return grid() * grid() + (class_token() ? 1 : 0); }
  int heads() const noexcept { return width / head_width; }
  // int(width * mlp_ratio) as open_clip and timm compute it (SO400M: 1152 * 3.7362 -> 4304),
  // except that a product within 1e-6 of an integer is that integer (a ratio written as
  // mlp / width, e.g. 4304 / 1152, may multiply back to 4303.9999999).
  int mlp_width() const noexcept {
    const double m = width * mlp_ratio, r = std::round(m);
    return static_cast<int>(std::fabs(m - r) < 1e-6 ? r : std::floor(m));
  }
};

// Reads and validates config.json: `vision_cfg` {image_size, patch_size, width, layers
// required; head_width (default 64), mlp_ratio (4.0); open_clip options that change the math
// are accepted only at their neutral value; `timm_model_name` non-null selects kTimmMap and then
// needs `timm_pool` "map" and `timm_proj` "none"}, `embed_dim` (required; = width for
// kTimmMap), `quick_gelu` (false), `layer_norm_eps` (1e-5; kTimmMap 1e-6), `mean`/`std`
// (OpenAI; kTimmMap 0.5). Optional derived fields (`heads`, `grid`,
// `num_tokens`, `mlp_width`, `pool_type`) are checked for consistency; other top-level keys
// (provenance notes) are ignored. Errors name the file and field.
Expected<ClipTowerConfig> parse_clip_tower_config(const std::string& path);
// The tensors visual.safetensors must hold for this config (open_clip names, `visual.` prefix;
// kTimmMap: timm names under `visual.trunk.`).
std::vector<TensorSpec> clip_tower_tensor_specs(const ClipTowerConfig& config);

struct ClipTowerOptions {
  kernels::Isa isa = kernels::Isa::kScalar;
  int max_batch = 1;
  Placement placement = Placement::kDynamic;
  std::size_t arena_limit_bytes = 0;  // 0: no limit
  // Adds copy nodes that keep the activations after ln_pre and after each block (for tests;
  // costs a copy of the token stream per block). Without it those taps are null.
  bool debug_taps = false;
};

class ClipTower {
 public:
  // dir/config.json + dir/visual.safetensors.
  static Expected<std::unique_ptr<ClipTower>> load(const std::string& dir, WorkerPool& pool,
                                                   const ClipTowerOptions& options);
  static Expected<std::unique_ptr<ClipTower>> build(const ClipTowerConfig& config,
                                                    const SafeTensors& weights, WorkerPool& pool,
                                                    const ClipTowerOptions& options);

  const ClipTowerConfig& config() const noexcept { return config_; }
  int max_batch() const noexcept { return max_batch_; }
  // Normalised input crops: [max_batch][3][image_size][image_size].
  float* input() noexcept { return input_; }
  std::size_t input_floats_per_item() const noexcept;
  // [max_batch][embed_dim], L2-normalised; valid after run().
  const float* output() const noexcept { return output_; }

  // Taps, valid after run() for the first `batch` items. Token buffers are
  // [max_batch][tokens][width] with token 0 the class token (kOpenClip; kTimmMap has none).
  const float* tokens_after_last_block() const noexcept { return x_; }  // before ln_post
  // After ln_post (kTimmMap: after the trunk's final `norm`).
  const float* after_ln_post() const noexcept { return ln_post_; }
  // [max_batch][embed_dim] before L2 normalisation (kTimmMap: the attn_pool output).
  const float* pooled() const noexcept { return pooled_; }
  // Only with debug_taps (else null). after_ln_pre: the input of block 0 (kTimmMap has no
  // ln_pre: patch embedding + pos_embed).
  const float* after_ln_pre() const noexcept { return tap_ln_pre_; }
  const float* block_out(int i) const noexcept {
    return tap_blocks_ == nullptr ? nullptr : tap_blocks_ + block_tap_stride_ * i;
  }

  // 1 <= batch <= max_batch.
  void run(int batch) noexcept { graph_.run(batch); }
  Graph& graph() noexcept { return graph_; }
  std::size_t arena_bytes() const noexcept { return arena_.bytes_capacity(); }
  std::size_t weight_bytes() const noexcept { return params_.size_bytes(); }

 private:
  ClipTower() = default;
  ClipTowerConfig config_;
  Arena arena_;
  AlignedBuffer params_;
  Graph graph_;
  int max_batch_ = 1;
  float* input_ = nullptr;
  float* output_ = nullptr;
  float* x_ = nullptr;
  float* ln_post_ = nullptr;
  float* pooled_ = nullptr;
  float* tap_ln_pre_ = nullptr;
  float* tap_blocks_ = nullptr;
  std::size_t block_tap_stride_ = 0;
};

}  // namespace anomnovic::runtime
