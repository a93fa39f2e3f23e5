// tiny_classifier.hpp: a classifier model directory for the classifier / pipeline / detect
// tests: the shared novic-decoder fixture (F = 32, 120 nouns) as the decoder directory plus
// tower/ with seeded random open_clip ViT weights of embed_dim 32 (a 32 px, patch 16, width 32,
// one-block tower). Files are copied from `shared_fixtures` into `dir` at test time.
#pragma once

#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/runtime/safetensors.hpp"

namespace anomnovic::testing {

// Writes dir/config.json (open_clip schema) and dir/visual.safetensors with N(0, scale) weights
// (LayerNorm weights 1 + N(0, 0.1)); scales large enough that different crops give clearly
// different embeddings.
inline runtime::Result write_random_tower(const std::string& dir, int embed_dim, unsigned seed,
                                          int image_size = 32) {
  std::filesystem::create_directories(dir);
  {
    std::ofstream f(dir + "/config.json");
    f << "{\"embed_dim\": " << embed_dim << ", \"vision_cfg\": {\"image_size\": " << image_size
      << ", \"patch_size\": 16, \"width\": 32, \"layers\": 1, \"head_width\": 16}}\n";
    if (!f) return runtime::make_error(runtime::Status::kIoError, dir + ": cannot write config");
  }
  auto cfg = runtime::parse_clip_tower_config(dir + "/config.json");
  if (!cfg) return cfg.error();
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  const std::vector<runtime::TensorSpec> specs = runtime::clip_tower_tensor_specs(*cfg);
  std::vector<std::vector<float>> data(specs.size());
  std::vector<runtime::TensorWrite> writes;
  for (std::size_t i = 0; i < specs.size(); ++i) {
    const runtime::TensorSpec& s = specs[i];
    std::size_t n = 1;
    for (auto d : s.shape) n *= static_cast<std::size_t>(d);
    const bool is_ln = s.name.find("ln_") != std::string::npos;
    const bool is_weight =
        s.name.size() > 7 && s.name.compare(s.name.size() - 7, 7, ".weight") == 0;
    float scale = 0.1f, offset = 0.0f;
    if (is_ln && is_weight) {
      scale = 0.1f;
      offset = 1.0f;
    } else if (s.name.find("conv1") != std::string::npos || s.name == "visual.proj") {
      scale = 0.3f;
    }
    data[i].resize(n);
    for (float& v : data[i]) v = offset + scale * normal(rng);
    writes.push_back({s.name, runtime::DType::kF32, s.shape, data[i].data()});
  }
  return runtime::write_safetensors(dir + "/visual.safetensors", writes);
}

// dir/{config.json, model.safetensors, bpe_simple_vocab_16e6.txt.gz} from the fixtures and a
// random tower of embed_dim 32 in dir/tower.
inline runtime::Result write_tiny_classifier(const std::string& shared_fixtures,
                                             const std::string& dir, unsigned seed) {
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::create_directories(dir, ec);
  const std::string dec = shared_fixtures + "/novic-decoder";
  const auto opt = fs::copy_options::overwrite_existing;
  fs::copy_file(dec + "/config.json", dir + "/config.json", opt, ec);
  if (!ec) fs::copy_file(dec + "/decoder.safetensors", dir + "/model.safetensors", opt, ec);
  if (!ec) {
    fs::copy_file(shared_fixtures + "/clip-bpe/bpe_simple_vocab_16e6.txt.gz",
                  dir + "/bpe_simple_vocab_16e6.txt.gz", opt, ec);
  }
  if (ec) {
    return runtime::make_error(
        runtime::Status::kIoError,
        "copying the fixtures from " + shared_fixtures + ": " + ec.message());
  }
  for (const char* f : {"/config.json", "/model.safetensors", "/bpe_simple_vocab_16e6.txt.gz"}) {
    fs::permissions(dir + f, fs::perms::owner_read | fs::perms::owner_write, fs::perm_options::add,
                    ec);
  }
  return write_random_tower(dir + "/tower", 32, seed);
}

}  // namespace anomnovic::testing
