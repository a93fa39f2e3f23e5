// torch_novic.cpp: libtorch NOVIC decoder for training (see torch_novic.hpp).
#include "anomnovic/training/torch_novic.hpp"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <system_error>

#include "anomnovic/runtime/safetensors.hpp"

namespace anomnovic::training {
namespace {

namespace F = torch::nn::functional;
using runtime::NovicDecoderConfig;

const torch::Tensor& get(const NovicWeights& w, const std::string& name) {
  auto it = w.find(name);
  TORCH_CHECK(it != w.end(), "torch_novic: missing tensor '", name, "'");
  return it->second;
}

torch::Tensor norm(const NovicDecoderConfig& c, const torch::Tensor& x, const torch::Tensor& g) {
  return F::layer_norm(x, F::LayerNormFuncOptions({x.size(-1)}).weight(g).eps(c.layer_norm_eps));
}

// [S, S] additive mask: 0 where query i may see key j (j < P or j <= i), -inf elsewhere.
torch::Tensor prefix_causal_mask(int64_t S, int64_t P) {
  const torch::Tensor i = torch::arange(S).unsqueeze(1), j = torch::arange(S).unsqueeze(0);
  const torch::Tensor ok = (j < P).logical_or(j <= i);
  return torch::zeros({S, S}).masked_fill(ok.logical_not(), -INFINITY);
}

}  // namespace

NovicWeights random_novic_weights(const NovicDecoderConfig& cfg, std::uint64_t seed) {
  auto gen = at::detail::createCPUGenerator(seed);
  NovicWeights w;
  for (const runtime::TensorSpec& s : runtime::novic_decoder_tensor_specs(cfg)) {
    const std::vector<int64_t> shape(s.shape.begin(), s.shape.end());
    const torch::Tensor n = torch::randn(shape, gen, torch::kFloat);
    const std::string& k = s.name;
    torch::Tensor t;
    if (k.find("norm") != std::string::npos) {
      t = torch::ones(shape);
    } else if (k == "logits_linear.weight" || k == "pos_embedding.embedding.weight") {
      t = 0.02 * n;
    } else {
      t = n / std::sqrt(static_cast<double>(shape[1]));
    }
    w.emplace(k, t.contiguous());
  }
  return w;
}

torch::Tensor torch_novic_logits(const NovicDecoderConfig& c, const NovicWeights& w,
                                 const torch::Tensor& emb, const torch::Tensor& tokens) {
  const int64_t B = emb.size(0), T = tokens.size(1), P = c.prefix_len, H = c.hidden_dim;
  const int64_t S = P + T, nh = c.num_heads, hd = c.head_dim();
  TORCH_CHECK(T <= c.token_length - 1, "torch_novic_logits: ", T, " tokens, at most ",
              c.token_length - 1);
  const torch::Tensor e = F::normalize(emb, F::NormalizeFuncOptions().p(2).dim(-1).eps(1e-12));
  const torch::Tensor& pos = get(w, "pos_embedding.embedding.weight");
  const torch::Tensor& tied = get(w, "logits_linear.weight");
  torch::Tensor prefix = F::linear(e, get(w, "embed_mlp.mlp.0.weight")).view({B, P, H});
  torch::Tensor x = torch::cat({prefix, F::embedding(tokens, tied)}, 1) + pos.slice(0, 0, S);
  const torch::Tensor mask = prefix_causal_mask(S, P);
  const double scale = 1.0 / std::sqrt(static_cast<double>(hd));
  for (int l = 0; l < c.num_layers; ++l) {
    const std::string pre = "transformer.layers." + std::to_string(l) + ".";
    const torch::Tensor h = norm(c, x, get(w, pre + "norm1.weight"));
    const torch::Tensor qkv = F::linear(h, get(w, pre + "self_attn.in_proj_weight"))
                                  .view({B, S, 3, nh, hd})
                                  .permute({2, 0, 3, 1, 4});  // [3, B, nh, S, hd]
    const torch::Tensor att =
        torch::softmax(torch::matmul(qkv[0] * scale, qkv[1].transpose(-2, -1)) + mask, -1);
    const torch::Tensor o = torch::matmul(att, qkv[2]).transpose(1, 2).reshape({B, S, H});
    x = x + F::linear(o, get(w, pre + "self_attn.out_proj.weight"));
    const torch::Tensor h2 = norm(c, x, get(w, pre + "norm2.weight"));
    x = x + F::linear(F::gelu(F::linear(h2, get(w, pre + "linear1.weight"))),
                      get(w, pre + "linear2.weight"));
  }
  x = norm(c, x.slice(1, P - 1, S), get(w, "transformer.norm.weight"));
  return F::linear(x, tied);
}

GreedyResult torch_novic_greedy(const NovicDecoderConfig& c, const NovicWeights& w,
                                const torch::Tensor& emb, const runtime::TokenTrie& trie) {
  torch::NoGradGuard ng;
  GreedyResult r;
  int node = 0;
  std::vector<int64_t> toks;
  for (int s = 0; s < c.token_length - 1; ++s) {
    const torch::Tensor tk = torch::tensor(toks, torch::kLong).view({1, -1});
    const torch::Tensor lg = torch_novic_logits(c, w, emb.view({1, -1}), tk)[0][s];
    const torch::Tensor lp = torch::log_softmax(lg, -1);
    const float* p = lg.data_ptr<float>();
    int best = -1;
    for (int t : trie.child_tokens(node)) {
      if (s == 0 && t == 0) continue;
      if (best < 0 || p[t] > p[best]) best = t;
    }
    if (best < 0) return r;
    r.tokens.push_back(best);
    r.score += lp[best].item<float>();
    node = trie.child(node, best);
    if (best == 0) {
      r.target = trie.target(node);
      return r;
    }
    toks.push_back(best);
  }
  return r;
}

runtime::Result export_novic_decoder(const NovicDecoderConfig& c, const NovicWeights& w,
                                     const runtime::NovicVocab& vocab,
                                     const std::vector<int>& compact_unmap,
                                     const nlohmann::json& extra, const std::string& dir) {
  namespace fs = std::filesystem;
  auto bad = [&](const std::string& m) {
    return runtime::make_error(runtime::Status::kInvalidArgument, "export_novic_decoder: " + m);
  };
  if (static_cast<int>(compact_unmap.size()) != c.vocab_size) {
    return bad("compact_unmap has " + std::to_string(compact_unmap.size()) +
               " entries, vocab_size is " + std::to_string(c.vocab_size));
  }
  if (vocab.nouns.size() != vocab.tokens.size()) return bad("nouns / tokens count differ");
  for (std::size_t i = 0; i < vocab.tokens.size(); ++i) {
    const auto& t = vocab.tokens[i];
    if (t.empty() || t.back() != 0 || static_cast<int>(t.size()) > c.token_length) {
      return bad("noun '" + vocab.nouns[i] + "': tokens must end with 0 and be <= token_length");
    }
  }
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) return bad("cannot create directory '" + dir + "': " + ec.message());
  std::vector<torch::Tensor> keep;
  std::vector<runtime::TensorWrite> writes;
  const auto specs = runtime::novic_decoder_tensor_specs(c);
  keep.reserve(specs.size());
  for (const runtime::TensorSpec& s : specs) {
    auto it = w.find(s.name);
    if (it == w.end()) return bad("missing tensor '" + s.name + "'");
    keep.push_back(it->second.detach().to(torch::kCPU, torch::kFloat).contiguous());
    const torch::Tensor& t = keep.back();
    const std::vector<std::int64_t> shape(t.sizes().begin(), t.sizes().end());
    if (shape != std::vector<std::int64_t>(s.shape.begin(), s.shape.end())) {
      return bad("tensor '" + s.name + "' has the wrong shape");
    }
    writes.push_back({s.name, runtime::DType::kF32, shape, t.data_ptr()});
  }
  if (auto r = runtime::write_safetensors((fs::path(dir) / "model.safetensors").string(), writes);
      !r) {
    return r;
  }
  nlohmann::ordered_json j;
  j["model"] = {{"embed_dim", c.embed_dim},
                {"hidden_dim", c.hidden_dim},
                {"num_heads", c.num_heads},
                {"num_layers", c.num_layers},
                {"feedfwd_dim", c.feedfwd_dim},
                {"mlp_seq_len", c.prefix_len},
                {"layer_norm_eps", c.layer_norm_eps},
                {"head_dim", c.head_dim()},
                {"layer_activation", "gelu"},
                {"layer_norm_first", true},
                {"layer_bias", false},
                {"logits_bias", false},
                {"weight_tying", true},
                {"strictly_causal", false}};
  j["target_config"] = {{"vocab_size", c.vocab_size},
                        {"token_length", c.token_length},
                        {"start_token_id", nullptr},
                        {"end_token_id", 0},
                        {"pad_token_id", 0},
                        {"compact_ids", true},
                        {"compact_unmap", compact_unmap}};
  j["vocab"] = {{"nouns", vocab.nouns}, {"compact_tokens", vocab.tokens}};
  for (const auto& [k, v] : extra.items()) j[k] = v;
  const std::string path = (fs::path(dir) / "config.json").string();
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f << j.dump(1) << "\n";
  f.close();
  if (!f) return bad("cannot write '" + path + "'");
  return {};
}

}  // namespace anomnovic::training
