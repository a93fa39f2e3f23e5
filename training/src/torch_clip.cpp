// torch_clip.cpp: libtorch reference of the CLIP image towers (see torch_clip.hpp).
#include "anomnovic/training/torch_clip.hpp"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <system_error>

namespace anomnovic::training {
namespace {

namespace F = torch::nn::functional;
using runtime::ClipTowerArch;
using runtime::ClipTowerConfig;

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() &&
         s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

const torch::Tensor& get(const TowerWeights& w, const std::string& name) {
  auto it = w.find(name);
  TORCH_CHECK(it != w.end(), "torch_tower_forward: missing tensor '", name, "'");
  return it->second;
}

torch::Tensor ln(const torch::Tensor& x, const TowerWeights& w, const std::string& base,
                 double eps) {
  return F::layer_norm(x, F::LayerNormFuncOptions({x.size(-1)})
                              .weight(get(w, base + ".weight"))
                              .bias(get(w, base + ".bias"))
                              .eps(eps));
}

torch::Tensor lin(const torch::Tensor& x, const TowerWeights& w, const std::string& base) {
  return F::linear(x, get(w, base + ".weight"), get(w, base + ".bias"));
}

torch::Tensor act(const ClipTowerConfig& c, const torch::Tensor& x) {
  if (c.quick_gelu) return x * torch::sigmoid(1.702 * x);
  return F::gelu(x);  // exact (erf)
}

// open_clip ResidualAttentionBlock via nn.MultiheadAttention's functional forward.
torch::Tensor open_clip_block(const ClipTowerConfig& c, const TowerWeights& w,
                              const std::string& pre, torch::Tensor x) {
  const torch::Tensor y = ln(x, w, pre + "ln_1", c.layer_norm_eps).transpose(0, 1);  // [T,B,W]
  auto mha = F::multi_head_attention_forward(
      y, y, y,
      F::MultiheadAttentionForwardFuncOptions(
          c.width, c.heads(), get(w, pre + "attn.in_proj_weight"),
          get(w, pre + "attn.in_proj_bias"), torch::Tensor(), torch::Tensor(), false, 0.0,
          get(w, pre + "attn.out_proj.weight"), get(w, pre + "attn.out_proj.bias"))
          .training(false)
          .need_weights(false));
  x = x + std::get<0>(mha).transpose(0, 1);
  const torch::Tensor h = ln(x, w, pre + "ln_2", c.layer_norm_eps);
  return x + lin(act(c, lin(h, w, pre + "mlp.c_fc")), w, pre + "mlp.c_proj");
}

// softmax(q k^T * scale) v for [B,H,Nq,hd] x [B,H,N,hd].
torch::Tensor attend(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                     int head_width) {
  const double scale = 1.0 / std::sqrt(static_cast<double>(head_width));
  return torch::matmul(torch::softmax(torch::matmul(q * scale, k.transpose(-2, -1)), -1), v);
}

// timm Block (non-fused Attention path).
torch::Tensor timm_block(const ClipTowerConfig& c, const TowerWeights& w, const std::string& pre,
                         torch::Tensor x) {
  const int64_t B = x.size(0), N = x.size(1), C = x.size(2);
  torch::Tensor qkv = lin(ln(x, w, pre + "norm1", c.layer_norm_eps), w, pre + "attn.qkv")
                          .reshape({B, N, 3, c.heads(), c.head_width})
                          .permute({2, 0, 3, 1, 4});
  torch::Tensor o = attend(qkv[0], qkv[1], qkv[2], c.head_width).transpose(1, 2).reshape({B, N, C});
  x = x + lin(o, w, pre + "attn.proj");
  const torch::Tensor h = ln(x, w, pre + "norm2", c.layer_norm_eps);
  return x + lin(act(c, lin(h, w, pre + "mlp.fc1")), w, pre + "mlp.fc2");
}

}  // namespace

TowerWeights random_tower_weights(const ClipTowerConfig& cfg, std::uint64_t seed) {
  auto gen = at::detail::createCPUGenerator(seed);
  TowerWeights w;
  for (const runtime::TensorSpec& s : runtime::clip_tower_tensor_specs(cfg)) {
    const std::vector<int64_t> shape(s.shape.begin(), s.shape.end());
    const torch::Tensor n = torch::randn(shape, gen, torch::kFloat);
    const std::string& k = s.name;
    torch::Tensor t;
    const bool norm = k.find("ln_") != std::string::npos || k.find("norm") != std::string::npos;
    if (norm && ends_with(k, ".weight")) {
      t = 1.0 + 0.1 * n;
    } else if (norm && ends_with(k, ".bias")) {
      t = 0.05 * n;
    } else if (ends_with(k, "bias")) {
      t = 0.02 * n;
    } else if (ends_with(k, "class_embedding") || ends_with(k, "latent")) {
      t = 0.5 * n;
    } else if (ends_with(k, "positional_embedding") || ends_with(k, "pos_embed")) {
      t = 0.02 * n;
    } else if (ends_with(k, "visual.proj")) {  // [W, F], used as x @ proj
      t = n / std::sqrt(static_cast<double>(shape[0]));
    } else {  // [out, in...] weights
      int64_t fan_in = 1;
      for (std::size_t i = 1; i < shape.size(); ++i) fan_in *= shape[i];
      t = n / std::sqrt(static_cast<double>(fan_in));
    }
    w.emplace(k, t.contiguous());
  }
  return w;
}

runtime::Expected<TowerWeights> load_tower_weights(const ClipTowerConfig& cfg,
                                                   const runtime::SafeTensors& st) {
  TowerWeights w;
  for (const runtime::TensorSpec& s : runtime::clip_tower_tensor_specs(cfg)) {
    const std::vector<int64_t> shape(s.shape.begin(), s.shape.end());
    torch::Tensor t = torch::empty(shape, torch::kFloat);
    if (auto r = st.read_f32(s.name, s.shape, t.data_ptr<float>()); !r) return r.error();
    w.emplace(s.name, t);
  }
  return w;
}

runtime::Result export_tower(const ClipTowerConfig& cfg, const TowerWeights& w,
                             const std::string& dir) {
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) {
    return runtime::make_error(
        runtime::Status::kIoError,
        "export_tower: cannot create directory '" + dir + "': " + ec.message());
  }
  std::vector<torch::Tensor> keep;
  std::vector<runtime::TensorWrite> writes;
  const auto specs = runtime::clip_tower_tensor_specs(cfg);
  keep.reserve(specs.size());
  for (const runtime::TensorSpec& s : specs) {
    auto it = w.find(s.name);
    if (it == w.end())
      return runtime::make_error(runtime::Status::kInvalidArgument,
                                 "export_tower: missing tensor '" + s.name + "'");
    keep.push_back(it->second.detach().to(torch::kCPU, torch::kFloat).contiguous());
    const torch::Tensor& t = keep.back();
    writes.push_back({s.name, runtime::DType::kF32,
                      std::vector<std::int64_t>(t.sizes().begin(), t.sizes().end()), t.data_ptr()});
  }
  if (auto r = runtime::write_safetensors((fs::path(dir) / "visual.safetensors").string(), writes);
      !r)
    return r;
  nlohmann::ordered_json j;
  j["embed_dim"] = cfg.embed_dim;
  nlohmann::ordered_json v;
  v["image_size"] = cfg.image_size;
  v["patch_size"] = cfg.patch_size;
  v["width"] = cfg.width;
  v["layers"] = cfg.layers;
  v["head_width"] = cfg.head_width;
  v["mlp_ratio"] = cfg.mlp_ratio;
  if (cfg.arch == ClipTowerArch::kTimmMap) {
    v["timm_model_name"] = "vit_base_patch16_siglip_224";
    v["timm_pool"] = "map";
    v["timm_proj"] = "none";
  }
  j["vision_cfg"] = v;
  j["quick_gelu"] = cfg.quick_gelu;
  j["layer_norm_eps"] = cfg.layer_norm_eps;
  j["mean"] = std::vector<double>(cfg.input_mean.begin(), cfg.input_mean.end());
  j["std"] = std::vector<double>(cfg.input_std.begin(), cfg.input_std.end());
  const std::string cfg_path = (fs::path(dir) / "config.json").string();
  std::ofstream f(cfg_path, std::ios::binary | std::ios::trunc);
  f << j.dump(2) << "\n";
  f.close();
  if (!f)
    return runtime::make_error(runtime::Status::kIoError,
                               "export_tower: cannot write '" + cfg_path + "'");
  return {};
}

torch::Tensor torch_tower_forward(const ClipTowerConfig& c, const TowerWeights& w,
                                  const torch::Tensor& x, TowerTaps* taps) {
  const int64_t B = x.size(0), W = c.width;
  const bool timm = c.arch == ClipTowerArch::kTimmMap;
  const std::string tp = "visual.trunk.";
  torch::Tensor h;
  if (timm) {
    h = F::conv2d(
        x, get(w, tp + "patch_embed.proj.weight"),
        F::Conv2dFuncOptions().bias(get(w, tp + "patch_embed.proj.bias")).stride(c.patch_size));
    h = h.flatten(2).transpose(1, 2) + get(w, tp + "pos_embed");
  } else {
    h = F::conv2d(x, get(w, "visual.conv1.weight"), F::Conv2dFuncOptions().stride(c.patch_size));
    h = h.flatten(2).transpose(1, 2);
    const torch::Tensor cls = get(w, "visual.class_embedding").view({1, 1, W}).expand({B, 1, W});
    h = torch::cat({cls, h}, 1) + get(w, "visual.positional_embedding");
    h = ln(h, w, "visual.ln_pre", c.layer_norm_eps);
  }
  if (taps != nullptr) {
    taps->before_blocks = h;
    taps->blocks.clear();
  }
  for (int i = 0; i < c.layers; ++i) {
    const std::string idx = std::to_string(i);
    h = timm ? timm_block(c, w, tp + "blocks." + idx + ".", h)
             : open_clip_block(c, w, "visual.transformer.resblocks." + idx + ".", h);
    if (taps != nullptr) taps->blocks.push_back(h);
  }
  torch::Tensor pooled;
  if (timm) {
    h = ln(h, w, tp + "norm", c.layer_norm_eps);
    const std::string ap = tp + "attn_pool.";
    const int64_t N = h.size(1), H = c.heads(), hd = c.head_width;
    const torch::Tensor latent = get(w, ap + "latent").expand({B, 1, W});
    const torch::Tensor q = lin(latent, w, ap + "q").reshape({B, 1, H, hd}).transpose(1, 2);
    const torch::Tensor kv =
        lin(h, w, ap + "kv").reshape({B, N, 2, H, hd}).permute({2, 0, 3, 1, 4});
    torch::Tensor o = attend(q, kv[0], kv[1], c.head_width).transpose(1, 2).reshape({B, 1, W});
    o = lin(o, w, ap + "proj");
    o = o + lin(act(c, lin(ln(o, w, ap + "norm", c.layer_norm_eps), w, ap + "mlp.fc1")), w,
                ap + "mlp.fc2");
    pooled = o.select(1, 0);
  } else {
    h = ln(h, w, "visual.ln_post", c.layer_norm_eps);
    pooled = torch::matmul(h.select(1, 0), get(w, "visual.proj"));
  }
  if (taps != nullptr) {
    taps->final_norm = h;
    taps->pooled = pooled;
  }
  return F::normalize(pooled, F::NormalizeFuncOptions().p(2).dim(-1).eps(1e-12));
}

}  // namespace anomnovic::training
