// mae.hpp: the workspace MAE (facebookresearch MAE ViT, AnomNOVIC 5-channel head) as a graph
// on our kernels, at 0 % masking (inference).
//
//   auto cfg = parse_mae_config(dir + "/config.json");
//   auto model = MaeModel::load(dir, *pool, {.isa = Isa::kAvx512, .max_batch = 1});
//   std::memcpy((*model)->input(), normalized_chw, ...);   // [batch][in_ch][H][W]
//   (*model)->run(1);                                       // no allocation, lock or throw
//   const float* out = (*model)->output();                  // [batch][out_ch][H][W]
//
// The output is the raw decoder output after unpatchify (channel-fastest patch vectors,
// models.md §3.3): RGB reconstruction then table and anomaly logits (no sigmoid here).
// Weights are read from model.safetensors under the facebookresearch names (models.md §3.1);
// every name, shape and dtype is checked against the config before anything is packed.
#pragma once

#include <array>
#include <memory>
#include <string>
#include <vector>

#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/runtime/arena.hpp"
#include "anomnovic/runtime/graph.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/runtime/status.hpp"
#include "anomnovic/runtime/tensor.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::runtime {

struct MaeConfig {
  int image_size = 224;
  int patch_size = 16;
  int in_channels = 3;
  int out_channels = 5;
  int enc_width = 768;
  int enc_depth = 6;
  int enc_heads = 12;
  int dec_width = 512;
  int dec_depth = 8;
  int dec_heads = 16;
  double mlp_ratio = 4.0;
  double layer_norm_eps = 1e-6;
  std::array<float, 3> input_mean{0.485f, 0.456f, 0.406f};
  std::array<float, 3> input_std{0.229f, 0.224f, 0.225f};

  int grid() const noexcept { return image_size / patch_size; }
  int tokens() const noexcept { return grid() * grid() + 1; }
  int enc_mlp() const noexcept { return static_cast<int>(enc_width * mlp_ratio); }
  int dec_mlp() const noexcept { return static_cast<int>(dec_width * mlp_ratio); }
  // Multiply-accumulates of one forward at batch 1 (all matmuls), x2 for FLOPs.
  double flops() const noexcept;
};

// Reads and validates config.json (every field required; unknown fields are errors; sizes
// must divide: image by patch, widths by heads).
Expected<MaeConfig> parse_mae_config(const std::string& path);
// Writes config.json in the schema parse_mae_config reads.
Result write_mae_config(const MaeConfig& config, const std::string& path);
// The tensors model.safetensors must hold for this config (facebookresearch names).
std::vector<TensorSpec> mae_tensor_specs(const MaeConfig& config);

struct MaeOptions {
  kernels::Isa isa = kernels::Isa::kScalar;
  int max_batch = 1;
  Placement placement = Placement::kDynamic;
  std::size_t arena_limit_bytes = 0;  // 0: no limit
};

class MaeModel {
 public:
  // dir/config.json + dir/model.safetensors.
  static Expected<std::unique_ptr<MaeModel>> load(const std::string& dir, WorkerPool& pool,
                                                  const MaeOptions& options);
  static Expected<std::unique_ptr<MaeModel>> build(const MaeConfig& config,
                                                   const SafeTensors& weights, WorkerPool& pool,
                                                   const MaeOptions& options);

  const MaeConfig& config() const noexcept { return config_; }
  // Normalized input image(s): [max_batch][in_channels][image_size][image_size].
  float* input() noexcept { return input_; }
  std::size_t input_floats_per_item() const noexcept;
  // [max_batch][out_channels][image_size][image_size], valid after run().
  const float* output() const noexcept { return output_; }
  // The same buffers as views: [max_batch, channels, image_size, image_size].
  TensorView input_view() noexcept {
    return TensorView::contiguous(
        input_, {max_batch_, config_.in_channels, config_.image_size, config_.image_size});
  }
  ConstTensorView output_view() const noexcept {
    return ConstTensorView::contiguous(
        output_, {max_batch_, config_.out_channels, config_.image_size, config_.image_size});
  }
  std::size_t output_floats_per_item() const noexcept;

  void run(int batch) noexcept { graph_.run(batch); }
  Graph& graph() noexcept { return graph_; }
  std::size_t arena_bytes() const noexcept { return arena_.bytes_capacity(); }
  std::size_t weight_bytes() const noexcept { return params_.size_bytes(); }

 private:
  MaeModel() = default;
  MaeConfig config_;
  Arena arena_;
  AlignedBuffer params_;  // packed GEMM weights, biases, norms, positional tables
  Graph graph_;
  float* input_ = nullptr;
  float* output_ = nullptr;
  int max_batch_ = 1;
};

}  // namespace anomnovic::runtime
