// torch_clip.hpp: an independent libtorch reference forward of the CLIP image towers that
// runtime::ClipTower implements (both ClipTowerArch layouts), written from torch ops only
// (torch::nn::functional conv2d, layer_norm, linear, multi_head_attention_forward, gelu,
// softmax, normalize). Used by the golden tests and as the bench's libtorch baseline; never on
// the runtime's frame path. Weights are a name -> tensor map under exactly the names of
// runtime::clip_tower_tensor_specs (open_clip `visual.*`, timm `visual.trunk.*`).
//
//   kOpenClip: conv2d(no bias) -> cat(class_embedding) + positional_embedding -> ln_pre ->
//     blocks with F::multi_head_attention_forward (nn.MultiheadAttention's own code path, as
//     open_clip uses) and c_fc/act/c_proj -> ln_post -> token 0 @ proj -> normalize.
//   kTimmMap: conv2d(bias) + pos_embed -> timm Blocks (qkv reshape (B,N,3,H,hd), explicit
//     softmax(q k^T * scale) v, as timm's non-fused Attention) -> norm -> AttentionPoolLatent
//     (q(latent), kv(x) reshape (B,N,2,H,hd), softmax attention, proj, o + mlp(norm(o))) ->
//     normalize.
//
//   auto w = random_tower_weights(cfg, 7);
//   TowerTaps taps;
//   torch::Tensor emb = torch_tower_forward(cfg, w, x, &taps);   // x [B,3,S,S] float32
#pragma once

#include <torch/types.h>

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::training {

using TowerWeights = std::map<std::string, torch::Tensor>;

// Deterministic random weights from seed (a private CPU generator; the global RNG is not
// touched), every tensor of clip_tower_tensor_specs(cfg): Linear/conv/proj weights
// N(0, 1/fan_in) so that attention is not uniform at real widths, biases, embeddings and
// tokens N(0, 0.02)..N(0, 0.5), LayerNorm weight 1 + N(0, 0.1), bias N(0, 0.05).
TowerWeights random_tower_weights(const runtime::ClipTowerConfig& cfg, std::uint64_t seed);

// Reads every tensor of clip_tower_tensor_specs(cfg) from st (shape-checked, as float32).
runtime::Expected<TowerWeights> load_tower_weights(const runtime::ClipTowerConfig& cfg,
                                                   const runtime::SafeTensors& st);

// dir/config.json (the docs/clip_tower.md schema, read by parse_clip_tower_config) and
// dir/visual.safetensors (F32, the specs' order).
runtime::Result export_tower(const runtime::ClipTowerConfig& cfg, const TowerWeights& w,
                             const std::string& dir);

struct TowerTaps {
  torch::Tensor before_blocks;        // [B,T,W] the input of block 0
  std::vector<torch::Tensor> blocks;  // each [B,T,W]
  torch::Tensor final_norm;           // [B,T,W] after ln_post / norm
  torch::Tensor pooled;               // [B,F] before normalisation
};

// x: [B,3,S,S] float32 CPU (normalised) -> [B,F] L2-normalised embeddings. Call under
// torch::NoGradGuard. Throws c10::Error on misuse (missing tensor, wrong shape).
torch::Tensor torch_tower_forward(const runtime::ClipTowerConfig& cfg, const TowerWeights& w,
                                  const torch::Tensor& x, TowerTaps* taps = nullptr);

}  // namespace anomnovic::training
