// torch_mae.cpp: libtorch reference of the AnomNOVIC MAE (see torch_mae.hpp).
#include "anomnovic/training/torch_mae.hpp"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <system_error>
#include <utility>
#include <vector>

#include "anomnovic/runtime/safetensors.hpp"

namespace anomnovic::training {
namespace detail {

// timm 0.3.2 Attention (qkv_bias=True): names "qkv", "proj".
class MaeAttention : public torch::nn::Module {
 public:
  MaeAttention(int dim, int heads)
      : heads_(heads), scale_(std::pow(static_cast<double>(dim / heads), -0.5)) {
    qkv_ = register_module("qkv", torch::nn::Linear(dim, 3 * dim));
    proj_ = register_module("proj", torch::nn::Linear(dim, dim));
  }

  torch::Tensor forward(const torch::Tensor& x) {
    const int64_t b = x.size(0), n = x.size(1), c = x.size(2);
    // (B, N, 3, heads, hd) -> (3, B, heads, N, hd): q = rows 0..C-1 of qkv.weight, etc.
    torch::Tensor qkv = qkv_->forward(x).reshape({b, n, 3, heads_, c / heads_});
    qkv = qkv.permute({2, 0, 3, 1, 4});
    torch::Tensor q = qkv[0], k = qkv[1], v = qkv[2];
    torch::Tensor a = torch::matmul(q, k.transpose(-2, -1)) * scale_;
    a = a.softmax(-1);
    torch::Tensor o = torch::matmul(a, v).transpose(1, 2).reshape({b, n, c});
    return proj_->forward(o);
  }

 private:
  int64_t heads_;
  double scale_;
  torch::nn::Linear qkv_{nullptr}, proj_{nullptr};
};

// timm 0.3.2 Mlp: names "fc1", "fc2", exact GELU in between.
class MaeMlp : public torch::nn::Module {
 public:
  MaeMlp(int dim, int hidden) {
    fc1_ = register_module("fc1", torch::nn::Linear(dim, hidden));
    fc2_ = register_module("fc2", torch::nn::Linear(hidden, dim));
  }
  torch::Tensor forward(const torch::Tensor& x) {
    return fc2_->forward(torch::gelu(fc1_->forward(x), "none"));
  }

 private:
  torch::nn::Linear fc1_{nullptr}, fc2_{nullptr};
};

// timm 0.3.2 Block (no drop-path / layer-scale at inference). Registration order matches
// timm: norm1, attn, norm2, mlp.
class MaeBlock : public torch::nn::Module {
 public:
  MaeBlock(int dim, int heads, int hidden, double eps) {
    auto ln = [&] { return torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim}).eps(eps)); };
    norm1_ = register_module("norm1", ln());
    attn_ = register_module("attn", std::make_shared<MaeAttention>(dim, heads));
    norm2_ = register_module("norm2", ln());
    mlp_ = register_module("mlp", std::make_shared<MaeMlp>(dim, hidden));
  }
  torch::Tensor forward(torch::Tensor x) {
    x = x + attn_->forward(norm1_->forward(x));
    x = x + mlp_->forward(norm2_->forward(x));
    return x;
  }

 private:
  torch::nn::LayerNorm norm1_{nullptr}, norm2_{nullptr};
  std::shared_ptr<MaeAttention> attn_;
  std::shared_ptr<MaeMlp> mlp_;
};

// timm PatchEmbed: Conv2d(k = stride = patch, bias) named "proj".
class MaePatchEmbed : public torch::nn::Module {
 public:
  MaePatchEmbed(int in_ch, int width, int patch) {
    proj_ = register_module(
        "proj", torch::nn::Conv2d(torch::nn::Conv2dOptions(in_ch, width, patch).stride(patch)));
  }
  torch::Tensor forward(const torch::Tensor& x) { return proj_->forward(x); }

 private:
  torch::nn::Conv2d proj_{nullptr};
};

}  // namespace detail

namespace {

using anomnovic::runtime::make_error;
using anomnovic::runtime::Result;
using anomnovic::runtime::Status;

// Registers a container module whose children are named "0", "1", ... (what a Python
// nn.ModuleList produces in the state dict).
std::vector<std::shared_ptr<detail::MaeBlock>> make_blocks(torch::nn::Module& parent,
                                                           const std::string& name, int depth,
                                                           int dim, int heads, int hidden,
                                                           double eps) {
  auto list = parent.register_module(name, std::make_shared<torch::nn::Module>());
  std::vector<std::shared_ptr<detail::MaeBlock>> out;
  for (int i = 0; i < depth; ++i) {
    out.push_back(list->register_module(
        std::to_string(i), std::make_shared<detail::MaeBlock>(dim, heads, hidden, eps)));
  }
  return out;
}

void xavier_uniform(torch::Tensor& w, int64_t fan_in, int64_t fan_out, at::Generator& gen) {
  const double bound = std::sqrt(6.0 / static_cast<double>(fan_in + fan_out));
  w.uniform_(-bound, bound, gen);
}

// Float -> double with the shortest decimal that round-trips the float (0.485f -> 0.485),
// so that config.json shows the intended values.
double shortest_double(float f) {
  char buf[64];
  auto res = std::to_chars(buf, buf + sizeof(buf) - 1, f);
  *res.ptr = '\0';
  return std::strtod(buf, nullptr);
}

}  // namespace

torch::Tensor sincos_pos_embed(int dim, int grid, bool cls) {
  TORCH_CHECK(dim > 0 && dim % 4 == 0,
              "sincos_pos_embed: dim must be a positive multiple of 4, got ", dim);
  TORCH_CHECK(grid > 0, "sincos_pos_embed: grid must be positive, got ", grid);
  const int quarter = dim / 4;  // frequencies per half
  const int half = dim / 2;
  const int rows = (cls ? 1 : 0) + grid * grid;
  torch::Tensor out = torch::zeros({rows, dim}, torch::kFloat);
  float* p = out.data_ptr<float>();
  std::vector<double> omega(quarter);
  for (int m = 0; m < quarter; ++m) {
    // numpy: omega = arange(D/2 / 2) / (D/2 / 2.); omega = 1. / 10000**omega
    omega[m] = 1.0 / std::pow(10000.0, static_cast<double>(m) / static_cast<double>(quarter));
  }
  for (int i = 0; i < grid; ++i) {
    for (int j = 0; j < grid; ++j) {
      float* row = p + static_cast<int64_t>((cls ? 1 : 0) + i * grid + j) * dim;
      for (int m = 0; m < quarter; ++m) {
        const double aj = static_cast<double>(j) * omega[m];  // column: first half
        const double ai = static_cast<double>(i) * omega[m];  // row: second half
        row[m] = static_cast<float>(std::sin(aj));
        row[quarter + m] = static_cast<float>(std::cos(aj));
        row[half + m] = static_cast<float>(std::sin(ai));
        row[half + quarter + m] = static_cast<float>(std::cos(ai));
      }
    }
  }
  return out;
}

torch::Tensor unpatchify(const torch::Tensor& tokens, int patch_size, int channels) {
  TORCH_CHECK(tokens.dim() == 3, "unpatchify: tokens must be [B, L, p*p*C], got ", tokens.sizes());
  const int64_t b = tokens.size(0), l = tokens.size(1);
  const int64_t p = patch_size, c = channels;
  const auto g = static_cast<int64_t>(std::llround(std::sqrt(static_cast<double>(l))));
  TORCH_CHECK(g * g == l, "unpatchify: token count ", l, " is not a square");
  TORCH_CHECK(tokens.size(2) == p * p * c, "unpatchify: expected ", p * p * c,
              " values per token, got ", tokens.size(2));
  // nhwpqc -> nchpwq
  return tokens.reshape({b, g, g, p, p, c})
      .permute({0, 5, 1, 3, 2, 4})
      .reshape({b, c, g * p, g * p});
}

torch::Tensor patchify(const torch::Tensor& image, int patch_size) {
  TORCH_CHECK(image.dim() == 4, "patchify: image must be [B, C, H, W], got ", image.sizes());
  const int64_t b = image.size(0), c = image.size(1), p = patch_size;
  TORCH_CHECK(image.size(2) == image.size(3) && image.size(2) % p == 0,
              "patchify: image must be square with side divisible by ", p, ", got ", image.sizes());
  const int64_t g = image.size(2) / p;
  // nchpwq -> nhwpqc
  return image.reshape({b, c, g, p, g, p})
      .permute({0, 2, 4, 3, 5, 1})
      .reshape({b, g * g, p * p * c});
}

TorchMae::TorchMae(const MaeConfig& cfg, std::uint64_t seed, MaeInit init) : cfg_(cfg) {
  TORCH_CHECK(cfg.patch_size > 0 && cfg.image_size % cfg.patch_size == 0, "TorchMae: image_size ",
              cfg.image_size, " not divisible by patch_size ", cfg.patch_size);
  TORCH_CHECK(cfg.enc_width % cfg.enc_heads == 0 && cfg.dec_width % cfg.dec_heads == 0,
              "TorchMae: widths must be divisible by heads");
  // torch::nn submodule constructors draw their default init from the global generator;
  // save its state here and restore it below so that callers' RNG streams are unaffected.
  at::Generator global_gen = at::detail::getDefaultCPUGenerator();
  torch::Tensor global_state;
  {
    std::lock_guard<std::mutex> lock(global_gen.mutex());
    global_state = global_gen.get_state();
  }

  const int g = cfg.image_size / cfg.patch_size;
  const int tokens = 1 + g * g;
  const int enc_hidden = static_cast<int>(cfg.enc_width * cfg.mlp_ratio);
  const int dec_hidden = static_cast<int>(cfg.dec_width * cfg.mlp_ratio);
  const double eps = cfg.layer_norm_eps;
  auto ln = [&](int d) { return torch::nn::LayerNorm(torch::nn::LayerNormOptions({d}).eps(eps)); };

  // Own parameters first (state-dict order of MaskedAutoencoderViT), then submodules.
  cls_token_ = register_parameter("cls_token", torch::zeros({1, 1, cfg.enc_width}));
  pos_embed_ = register_parameter("pos_embed", torch::zeros({1, tokens, cfg.enc_width}),
                                  /*requires_grad=*/false);
  mask_token_ = register_parameter("mask_token", torch::zeros({1, 1, cfg.dec_width}));
  decoder_pos_embed_ = register_parameter(
      "decoder_pos_embed", torch::zeros({1, tokens, cfg.dec_width}), /*requires_grad=*/false);

  patch_embed_ = register_module(
      "patch_embed",
      std::make_shared<detail::MaePatchEmbed>(cfg.in_channels, cfg.enc_width, cfg.patch_size));
  blocks_ =
      make_blocks(*this, "blocks", cfg.enc_depth, cfg.enc_width, cfg.enc_heads, enc_hidden, eps);
  norm_ = register_module("norm", ln(cfg.enc_width));
  decoder_embed_ =
      register_module("decoder_embed", torch::nn::Linear(cfg.enc_width, cfg.dec_width));
  decoder_blocks_ = make_blocks(*this, "decoder_blocks", cfg.dec_depth, cfg.dec_width,
                                cfg.dec_heads, dec_hidden, eps);
  decoder_norm_ = register_module("decoder_norm", ln(cfg.dec_width));
  decoder_pred_ = register_module(
      "decoder_pred",
      torch::nn::Linear(cfg.dec_width, cfg.patch_size * cfg.patch_size * cfg.out_channels));

  // Deterministic init from a private generator; module traversal order is fixed.
  torch::NoGradGuard no_grad;
  at::Generator gen = at::detail::createCPUGenerator(seed);
  pos_embed_.copy_(sincos_pos_embed(cfg.enc_width, g, true).unsqueeze(0));
  decoder_pos_embed_.copy_(sincos_pos_embed(cfg.dec_width, g, true).unsqueeze(0));
  cls_token_.normal_(0.0, 0.02, gen);
  mask_token_.normal_(0.0, 0.02, gen);
  for (const auto& m : modules(/*include_self=*/false)) {
    if (auto* lin = dynamic_cast<torch::nn::LinearImpl*>(m.get())) {
      xavier_uniform(lin->weight, lin->weight.size(1), lin->weight.size(0), gen);
      if (init == MaeInit::kMae) {
        lin->bias.zero_();
      } else {
        lin->bias.normal_(0.0, 0.02, gen);  // MAE: 0; perturbed
      }
    } else if (auto* ln_m = dynamic_cast<torch::nn::LayerNormImpl*>(m.get())) {
      if (init == MaeInit::kMae) {
        ln_m->weight.fill_(1.0);
        ln_m->bias.zero_();
      } else {
        ln_m->weight.normal_(1.0, 0.1, gen);  // MAE: 1; perturbed
        ln_m->bias.normal_(0.0, 0.05, gen);   // MAE: 0; perturbed
      }
    } else if (auto* conv = dynamic_cast<torch::nn::Conv2dImpl*>(m.get())) {
      const int64_t fan_in = conv->weight[0].numel();
      const int64_t fan_out = conv->weight.size(0);
      xavier_uniform(conv->weight, fan_in, fan_out, gen);  // MAE: xavier on w.view(out, -1)
      const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));  // Conv2d default
      conv->bias.uniform_(-bound, bound, gen);
      if (init == MaeInit::kPerturbed) {
        conv->bias.add_(torch::empty_like(conv->bias).normal_(0.0, 0.02, gen));
      }
    }
  }
  std::lock_guard<std::mutex> lock(global_gen.mutex());
  global_gen.set_state(global_state);
}

torch::Tensor TorchMae::encode_patches(const torch::Tensor& x) {
  TORCH_CHECK(x.dim() == 4 && x.size(1) == cfg_.in_channels && x.size(2) == cfg_.image_size &&
                  x.size(3) == cfg_.image_size,
              "TorchMae::forward: expected input [B, ", cfg_.in_channels, ", ", cfg_.image_size,
              ", ", cfg_.image_size, "], got ", x.sizes());
  torch::Tensor t = patch_embed_->forward(x).flatten(2).transpose(1, 2);  // [B, L, We]
  return t + pos_embed_.slice(1, 1);
}

torch::Tensor TorchMae::decode(torch::Tensor t) {
  t = t + decoder_pos_embed_;
  for (auto& blk : decoder_blocks_) t = blk->forward(t);
  t = decoder_norm_->forward(t);
  t = decoder_pred_->forward(t);
  return t.slice(1, 1).contiguous();  // drop CLS
}

torch::Tensor TorchMae::forward_tokens(const torch::Tensor& x) {
  torch::Tensor t = encode_patches(x);
  const int64_t b = x.size(0);
  torch::Tensor cls = (cls_token_ + pos_embed_.slice(1, 0, 1)).expand({b, -1, -1});
  t = torch::cat({cls, t}, 1);
  for (auto& blk : blocks_) t = blk->forward(t);
  t = norm_->forward(t);
  return decode(decoder_embed_->forward(t));
}

torch::Tensor TorchMae::forward_masked(const torch::Tensor& x, double mask_ratio,
                                       at::Generator& gen) {
  TORCH_CHECK(mask_ratio >= 0.0 && mask_ratio < 1.0, "forward_masked: mask_ratio ", mask_ratio,
              " outside [0, 1)");
  torch::Tensor t = encode_patches(x);
  const int64_t b = t.size(0), l = t.size(1), we = t.size(2);
  const auto keep = static_cast<int64_t>(static_cast<double>(l) * (1.0 - mask_ratio));
  if (keep >= l) return forward(x);
  torch::Tensor noise = torch::rand({b, l}, gen, torch::TensorOptions().dtype(torch::kFloat));
  torch::Tensor ids_shuffle = noise.argsort(/*dim=*/int64_t{1});
  torch::Tensor ids_restore = ids_shuffle.argsort(/*dim=*/int64_t{1});
  torch::Tensor ids_keep = ids_shuffle.slice(1, 0, keep);
  t = t.gather(1, ids_keep.unsqueeze(-1).expand({b, keep, we}));
  torch::Tensor cls = (cls_token_ + pos_embed_.slice(1, 0, 1)).expand({b, -1, -1});
  t = torch::cat({cls, t}, 1);
  for (auto& blk : blocks_) t = blk->forward(t);
  t = norm_->forward(t);
  t = decoder_embed_->forward(t);
  const int64_t wd = t.size(2);
  torch::Tensor rest = torch::cat({t.slice(1, 1), mask_token_.expand({b, l - keep, wd})}, 1);
  rest = rest.gather(1, ids_restore.unsqueeze(-1).expand({b, l, wd}));
  torch::Tensor tokens = decode(torch::cat({t.slice(1, 0, 1), rest}, 1));
  return unpatchify(tokens, cfg_.patch_size, cfg_.out_channels);
}

torch::Tensor TorchMae::forward(const torch::Tensor& x) {
  return unpatchify(forward_tokens(x), cfg_.patch_size, cfg_.out_channels);
}

std::int64_t TorchMae::parameter_count() const {
  std::int64_t n = 0;
  for (const auto& p : parameters()) n += p.numel();
  return n;
}

Result export_mae(const TorchMae& m, const MaeConfig& cfg, const std::string& dir) {
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) {
    return make_error(Status::kIoError,
                      "export_mae: cannot create directory '" + dir + "': " + ec.message());
  }

  std::vector<torch::Tensor> keep;  // owns the contiguous float copies during the write
  std::vector<anomnovic::runtime::TensorWrite> writes;
  const auto params = m.named_parameters();
  keep.reserve(params.size());
  writes.reserve(params.size());
  for (const auto& item : params) {
    keep.push_back(item.value().detach().to(torch::kCPU, torch::kFloat).contiguous());
    const torch::Tensor& t = keep.back();
    writes.push_back({item.key(), anomnovic::runtime::DType::kF32,
                      std::vector<std::int64_t>(t.sizes().begin(), t.sizes().end()), t.data_ptr()});
  }
  const std::string st_path = (fs::path(dir) / "model.safetensors").string();
  if (auto r = anomnovic::runtime::write_safetensors(st_path, writes); !r) return r;

  nlohmann::ordered_json j;
  j["architecture"] = "mae_vit";
  j["image_size"] = cfg.image_size;
  j["patch_size"] = cfg.patch_size;
  j["in_channels"] = cfg.in_channels;
  j["out_channels"] = cfg.out_channels;
  j["encoder"] = {{"width", cfg.enc_width}, {"depth", cfg.enc_depth}, {"heads", cfg.enc_heads}};
  j["decoder"] = {{"width", cfg.dec_width}, {"depth", cfg.dec_depth}, {"heads", cfg.dec_heads}};
  j["mlp_ratio"] = cfg.mlp_ratio;
  j["layer_norm_eps"] = cfg.layer_norm_eps;
  j["input_mean"] = nlohmann::ordered_json::array();
  j["input_std"] = nlohmann::ordered_json::array();
  for (int c = 0; c < 3; ++c) {
    j["input_mean"].push_back(shortest_double(cfg.input_mean[c]));
    j["input_std"].push_back(shortest_double(cfg.input_std[c]));
  }
  const std::string cfg_path = (fs::path(dir) / "config.json").string();
  std::ofstream f(cfg_path, std::ios::binary | std::ios::trunc);
  f << j.dump(2) << "\n";
  f.close();
  if (!f) {
    return make_error(Status::kIoError, "export_mae: cannot write '" + cfg_path + "'");
  }
  return {};
}

namespace {

// "blocks.3.attn.qkv.weight" -> {"blocks", 3}; anything else -> {"", -1}.
std::pair<std::string, long> block_of(const std::string& name) {
  for (const char* prefix : {"decoder_blocks.", "blocks."}) {
    const std::size_t n = std::strlen(prefix);
    if (name.compare(0, n, prefix) != 0) continue;
    const char* end = name.data() + name.size();
    long index = -1;
    const auto [p, ec] = std::from_chars(name.data() + n, end, index);
    if (ec != std::errc{} || p == end || *p != '.') return {"", -1};
    return {std::string(prefix, n - 1), index};
  }
  return {"", -1};
}

}  // namespace

Result load_mae_weights(TorchMae& m, const std::string& dir, bool grow) {
  const std::string path = (std::filesystem::path(dir) / "model.safetensors").string();
  auto st = anomnovic::runtime::SafeTensors::open(path);
  if (!st) return st.error();
  const auto params = m.named_parameters();
  // With grow: the blocks each stack holds in the file (the highest index + 1); the model's
  // blocks at or beyond that are new and not read.
  std::map<std::string, long> file_depth{{"blocks", 0}, {"decoder_blocks", 0}};
  if (grow) {
    for (const auto& t : st->tensors()) {
      const auto [stack, index] = block_of(t.name);
      if (index >= 0) file_depth[stack] = std::max(file_depth[stack], index + 1);
    }
    for (const auto& [stack, depth] : file_depth) {
      const long model_depth = stack == "blocks" ? m.config().enc_depth : m.config().dec_depth;
      if (depth > model_depth) {
        return make_error(Status::kShapeMismatch,
                          "'" + path + "': " + stack + ": the file has " + std::to_string(depth) +
                              " blocks, the model " + std::to_string(model_depth) +
                              " (--init-grow adds blocks, it does not drop them)");
      }
    }
  }
  const auto is_new = [&](const std::string& name) {
    if (!grow) return false;
    const auto [stack, index] = block_of(name);
    return index >= 0 && index >= file_depth[stack];
  };
  std::vector<anomnovic::runtime::TensorSpec> specs;
  std::vector<std::size_t> read;  // indices into params of the tensors read from the file
  specs.reserve(params.size());
  for (std::size_t i = 0; i < params.size(); ++i) {
    if (is_new(params[i].key())) continue;
    specs.push_back({params[i].key(), std::vector<std::int64_t>(params[i].value().sizes().begin(),
                                                                params[i].value().sizes().end())});
    read.push_back(i);
  }
  if (auto r = anomnovic::runtime::check_tensors(*st, specs); !r) return r;
  torch::NoGradGuard no_grad;
  for (std::size_t k = 0; k < read.size(); ++k) {
    auto& p = params[read[k]].value();
    torch::Tensor buf = torch::empty(p.sizes(), torch::kFloat);
    if (auto r = st->read_f32(specs[k].name, specs[k].shape, buf.data_ptr<float>()); !r) return r;
    p.copy_(buf);
  }
  // A new block's residual branches end in attn.proj and mlp.fc2: zeroed, the block is the
  // identity, so the grown model computes exactly what the file's model computed.
  for (const auto& item : params) {
    const std::string& name = item.key();
    if (!is_new(name)) continue;
    if (name.find(".attn.proj.") != std::string::npos ||
        name.find(".mlp.fc2.") != std::string::npos) {
      item.value().zero_();
    }
  }
  return {};
}

torch::Tensor shift_ensemble(TorchMae& m, const torch::Tensor& x, int per_axis) {
  namespace F = torch::nn::functional;
  const MaeConfig& c = m.config();
  const std::int64_t s = c.image_size, r = x.size(3);
  if (per_axis == 1 && r == s) return m.forward(x);
  const std::int64_t step = c.patch_size / per_axis;
  const std::int64_t n = (r - s + s - 1) / s + 1;
  std::vector<std::int64_t> axis;
  for (std::int64_t t = 0; t < n; ++t) {
    const std::int64_t b = n == 1 ? 0 : std::llround(double(t) * (r - s) / (n - 1));
    for (int i = 0; i < per_axis; ++i) axis.push_back(b - i * step);
  }
  const std::int64_t pad = s;  // enough for any origin in [-patch, r - s]
  const torch::Tensor padded =
      F::pad(x, F::PadFuncOptions({pad, pad, pad, pad}).mode(torch::kReplicate));
  std::vector<torch::Tensor> copies;
  for (std::int64_t oy : axis) {
    for (std::int64_t ox : axis) {
      copies.push_back(padded.slice(2, pad + oy, pad + oy + s).slice(3, pad + ox, pad + ox + s));
    }
  }
  torch::Tensor y = m.forward(torch::cat(copies, 0));  // [copies, C, S, S]
  y.slice(1, 3, 5).sigmoid_();
  // Accumulate on the padded canvas, then crop to the map.
  torch::Tensor sum = torch::zeros({1, y.size(1), r + 2 * pad, r + 2 * pad});
  torch::Tensor count = torch::zeros({1, 1, r + 2 * pad, r + 2 * pad});
  std::int64_t b = 0;
  for (std::int64_t oy : axis) {
    for (std::int64_t ox : axis) {
      sum.slice(2, pad + oy, pad + oy + s).slice(3, pad + ox, pad + ox + s) += y.slice(0, b, b + 1);
      count.slice(2, pad + oy, pad + oy + s).slice(3, pad + ox, pad + ox + s) += 1.0;
      ++b;
    }
  }
  torch::Tensor mean =
      (sum / count.clamp_min(1.0)).slice(2, pad, pad + r).slice(3, pad, pad + r).contiguous();
  const double lo = 1.0 / (1.0 + std::exp(16.0));
  mean.slice(1, 3, 5).copy_(torch::logit(mean.slice(1, 3, 5).clamp(lo, 1.0 - lo)).clamp(-16, 16));
  return mean;
}

}  // namespace anomnovic::training
