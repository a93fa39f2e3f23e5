// random_mae.hpp: writes an MAE model directory with seeded random weights (no libtorch),
// shaped by mae_tensor_specs(): weights ~ N(0, 0.02), biases ~ N(0, 0.02), LayerNorm weights
// ~ 1 + N(0, 0.1), positional tables ~ N(0, 0.5) (values of the sin-cos tables' scale).
#pragma once

#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/safetensors.hpp"

namespace anomnovic::testing {

inline runtime::Result write_random_mae(const runtime::MaeConfig& config, const std::string& dir,
                                        unsigned seed) {
  std::filesystem::create_directories(dir);
  if (auto r = runtime::write_mae_config(config, dir + "/config.json"); !r) return r;
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  const std::vector<runtime::TensorSpec> specs = runtime::mae_tensor_specs(config);
  std::vector<std::vector<float>> data(specs.size());
  std::vector<runtime::TensorWrite> writes;
  for (std::size_t i = 0; i < specs.size(); ++i) {
    const runtime::TensorSpec& s = specs[i];
    std::size_t n = 1;
    for (auto d : s.shape) n *= static_cast<std::size_t>(d);
    const bool is_norm = s.name.find("norm") != std::string::npos;
    const bool is_weight =
        s.name.size() > 7 && s.name.compare(s.name.size() - 7, 7, ".weight") == 0;
    const bool is_pos = s.name.find("pos_embed") != std::string::npos;
    float scale = 0.02f, offset = 0.0f;
    if (is_norm && is_weight) {
      scale = 0.1f;
      offset = 1.0f;
    } else if (is_norm) {
      scale = 0.05f;
    } else if (is_pos) {
      scale = 0.5f;
    }
    data[i].resize(n);
    for (float& v : data[i]) v = offset + scale * normal(rng);
    writes.push_back({s.name, runtime::DType::kF32, s.shape, data[i].data()});
  }
  return runtime::write_safetensors(dir + "/model.safetensors", writes);
}

}  // namespace anomnovic::testing
