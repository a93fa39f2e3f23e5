// torch_mae.hpp: an independent libtorch (torch::nn) reference of the AnomNOVIC MAE
// (facebookresearch/mae MaskedAutoencoderViT, timm 0.3.2 blocks), used by the golden test
// and by the benchmark's libtorch baseline. Test/bench support code only: it never runs
// on the per-frame path of the runtime, and torch itself reports misuse by throwing
// (c10::Error from TORCH_CHECK).
//
// Parameters are registered under exactly the facebookresearch state-dict names and in
// the state-dict order (a module's own parameters first, then its submodules in
// construction order):
//   cls_token [1,1,We], pos_embed [1,1+L,We], mask_token [1,1,Wd], decoder_pos_embed
//   [1,1+L,Wd], patch_embed.proj.{weight [We,Cin,p,p], bias}, blocks.{i}.{norm1, attn.qkv,
//   attn.proj, norm2, mlp.fc1, mlp.fc2}.{weight,bias}, norm.*, decoder_embed.*,
//   decoder_blocks.{i}.*, decoder_norm.*, decoder_pred.{weight [p*p*Cout,Wd], bias}
// with L = (image_size / patch_size)^2. pos_embed and decoder_pos_embed are the fixed
// 2-D sin-cos tables (registered with requires_grad = false, as in MAE).
//
// Forward at 0% masking (no shuffle), input already normalised:
//   patch_embed -> flatten -> + pos_embed[:,1:] -> prepend cls_token + pos_embed[:,:1]
//   -> blocks -> norm -> decoder_embed -> + decoder_pos_embed -> decoder_blocks
//   -> decoder_norm -> decoder_pred -> drop the CLS row -> [B, L, p*p*Cout]
//   -> unpatchify (channel fastest) -> [B, Cout, H, W].
// Block: x += attn.proj(attention(norm1(x))); x += mlp.fc2(gelu(mlp.fc1(norm2(x)))),
// GELU exact (erf), attention scale head_dim^-0.5, all in float32.
//
// Usage:
//   torch::set_num_threads(n);                       // the caller's choice
//   auto mae = std::make_shared<TorchMae>(MaeConfig{}, /*seed=*/1234);
//   torch::NoGradGuard no_grad; mae->eval();
//   torch::Tensor img = mae->forward(x);             // x: [B, 3, 224, 224] float32 CPU
//   if (auto r = export_mae(*mae, mae->config(), dir); !r) die(r.error().message);
#pragma once

#include <torch/nn/module.h>

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace torch::nn {
class LinearImpl;
class LayerNormImpl;
}  // namespace torch::nn

namespace anomnovic::training {

struct MaeConfig {
  int image_size = 224, patch_size = 16, in_channels = 3, out_channels = 5;
  int enc_width = 768, enc_depth = 6, enc_heads = 12, dec_width = 512, dec_depth = 8,
      dec_heads = 16;
  double mlp_ratio = 4.0, layer_norm_eps = 1e-6;
  std::array<float, 3> input_mean{0.485f, 0.456f, 0.406f}, input_std{0.229f, 0.224f, 0.225f};
};

namespace detail {
class MaeBlock;       // timm 0.3.2 Block (defined in torch_mae.cpp)
class MaePatchEmbed;  // PatchEmbed: a Conv2d named "proj"
}  // namespace detail

// kPerturbed: MAE's init plus perturbations (tests: no path is trivial); kMae: exactly MAE's
// _init_weights (Linear bias 0, LayerNorm 1 / 0), the starting point for training.
enum class MaeInit { kPerturbed, kMae };

class TorchMae : public torch::nn::Module {
 public:
  // Builds the model and initialises it deterministically from seed, with a private CPU
  // generator (the global torch RNG state is saved and restored around construction, so
  // the caller's random stream is unchanged). Init = MAE's
  // _init_weights (xavier-uniform Linear and patch-embed weights, N(0, 0.02) cls/mask
  // tokens, Conv2d default bias) followed by perturbations so that no path is trivial:
  // every Linear/Conv bias += N(0, 0.02), LayerNorm weight = 1 + N(0, 0.1), LayerNorm
  // bias = N(0, 0.05). The sin-cos tables are not perturbed.
  // Requires image_size % patch_size == 0, widths divisible by heads and by 4.
  TorchMae(const MaeConfig& cfg, std::uint64_t seed, MaeInit init = MaeInit::kPerturbed);

  // x: [B, in_channels, image_size, image_size] float32 -> [B, out_channels, H, W].
  torch::Tensor forward(const torch::Tensor& x);
  // Same up to decoder_pred, CLS row dropped: [B, L, p*p*out_channels].
  torch::Tensor forward_tokens(const torch::Tensor& x);
  // Training forward with MAE's random masking (models_mae.random_masking): per sample, the
  // L - floor(L * mask_ratio) tokens with the lowest U(0,1) noise from `gen` are encoded; the
  // decoder sees mask_token in the other positions (unshuffled), then decoder_pos_embed.
  // mask_ratio 0 is exactly forward(). Returns [B, out_channels, H, W].
  torch::Tensor forward_masked(const torch::Tensor& x, double mask_ratio, at::Generator& gen);

  const MaeConfig& config() const noexcept { return cfg_; }
  // Number of scalar parameters (sum of numel over named_parameters()).
  std::int64_t parameter_count() const;

 private:
  torch::Tensor encode_patches(const torch::Tensor& x);  // patch embed + pos, no CLS
  torch::Tensor decode(torch::Tensor t);                 // encoder output (with CLS) -> tokens
  MaeConfig cfg_;
  torch::Tensor cls_token_, pos_embed_, mask_token_, decoder_pos_embed_;
  std::shared_ptr<detail::MaePatchEmbed> patch_embed_;
  std::vector<std::shared_ptr<detail::MaeBlock>> blocks_, decoder_blocks_;
  std::shared_ptr<torch::nn::LayerNormImpl> norm_, decoder_norm_;
  std::shared_ptr<torch::nn::LinearImpl> decoder_embed_, decoder_pred_;
};

// The fixed 2-D sin-cos position embedding of MAE (util/pos_embed.py), float32 CPU,
// shape [(cls ? 1 : 0) + grid*grid, dim]. Token k = i*grid + j (row i, column j); the
// first dim/2 entries encode the column j, the last dim/2 the row i; each half is
// [sin(pos*w_0..w_{dim/4-1}), cos(pos*w_0..)] with w_m = 10000^(-m/(dim/4)), computed in
// double, rounded to float. The CLS row is zeros. Requires dim % 4 == 0.
torch::Tensor sincos_pos_embed(int dim, int grid, bool cls);

// tokens [B, g*g, p*p*C] -> image [B, C, g*p, g*p] with
//   image[b, c, hi*p+py, wj*p+px] = tokens[b, hi*g+wj, (py*p+px)*C + c].
torch::Tensor unpatchify(const torch::Tensor& tokens, int patch_size, int channels);
// Exact inverse: image [B, C, g*p, g*p] -> tokens [B, g*g, p*p*C].
torch::Tensor patchify(const torch::Tensor& image, int patch_size);

// The test-time window ensemble of component::MaeShifts (mae_shifts.hpp) in torch ops, written
// from that header's definition as a reference: x [1, C, R, R] (R = round(S * zoom)) ->
// [1, out_channels, R, R]. Windows: n = ceil((R - S) / S) + 1 origins per axis evenly spaced
// over [0, R - S] (rounded), each minus i * patch / per_axis for i < per_axis; a window is cut
// from x replicate-padded on every side; map pixel (u, v) averages the window outputs that
// cover it, RGB directly and channels 3, 4 as sigmoid probabilities, returned as logits of the
// mean clamped to +-16. per_axis 1 with R = S is m.forward(x).
torch::Tensor shift_ensemble(TorchMae& m, const torch::Tensor& x, int per_axis);

// Reads dir/model.safetensors (as export_mae writes it) into m's parameters: the file must hold
// exactly m's parameters by name, each with its shape (F32, F16 or BF16; runtime::check_tensors,
// whose Error names the file and the tensor that differs; m is then unchanged).
// grow: m may have more encoder and / or decoder blocks than the file (the file's blocks of
// each stack are read into m's first ones); every block beyond them keeps m's initialisation
// except attn.proj and mlp.fc2 (weights and biases), which are zeroed, so that it is the
// identity and m computes exactly what the file's model computes (fine-tuning a deeper model).
anomnovic::runtime::Result load_mae_weights(TorchMae& m, const std::string& dir, bool grow = false);

// Writes dir/model.safetensors (every named parameter, F32, in named_parameters() order)
// and dir/config.json ("architecture": "mae_vit", sizes, encoder/decoder, mlp_ratio,
// layer_norm_eps, input_mean, input_std), creating dir if missing. An Error names the
// path that failed.
anomnovic::runtime::Result export_mae(const TorchMae& m, const MaeConfig& cfg,
                                      const std::string& dir);

}  // namespace anomnovic::training
