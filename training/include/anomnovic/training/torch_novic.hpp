// torch_novic.hpp: a libtorch NOVIC PrefixedIterDecoder for training (`anomnovic-train
// classifier`), the same math as runtime::NovicDecoder (docs/novic.md, models.md §1.3), written
// from torch ops on a name -> tensor map under exactly the upstream state_dict names that the
// decoder directory's model.safetensors uses (runtime::novic_decoder_tensor_specs):
//
//   e / max(||e||, 1e-12) @ embed_mlp.mlp.0.weight^T -> P prefix vectors of H (+ pos[0..P)),
//   token c -> logits_linear.weight[c] (tied embedding) + pos[P + i],
//   L pre-norm layers without biases: x += out_proj(MHA(norm1(x))) with the prefix block
//   visible to itself and causal after (query i sees key j iff j < P or j <= i),
//   x += linear2(gelu_exact(linear1(norm2(x)))); transformer.norm; logits = h @ tied^T.
//
//   NovicWeights w = random_novic_weights(cfg, 7);        // requires_grad as wanted
//   torch::Tensor lg = torch_novic_logits(cfg, w, emb, tokens);   // [B, T+1, V]
//   export_novic_decoder(cfg, w, vocab, compact_unmap, extra, dir);
#pragma once

#include <torch/types.h>

#include <cstdint>
#include <map>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::training {

using NovicWeights = std::map<std::string, torch::Tensor>;

// Every tensor of novic_decoder_tensor_specs(cfg), from a private generator (the global RNG is
// not touched): Linear weights N(0, 1/fan_in), tied embedding and positions N(0, 0.02), norms 1.
NovicWeights random_novic_weights(const runtime::NovicDecoderConfig& cfg, std::uint64_t seed);

// emb: [B, F] (not necessarily normalised), tokens: [B, T] int64 compact ids (T <= Cmax - 1;
// padding positions after a sequence's end token only influence later positions, which the
// loss ignores). Returns the logits [B, T + 1, V]: row c predicts token c of the target from
// position P - 1 + c. Differentiable (call under NoGradGuard for inference).
torch::Tensor torch_novic_logits(const runtime::NovicDecoderConfig& cfg, const NovicWeights& w,
                                 const torch::Tensor& emb, const torch::Tensor& tokens);

// Greedy decoding guided by a trie (argmax of logits over the trie children; the first token
// may not be 0), as runtime GenerationConfig{k = 1, kPlain}. Returns the compact tokens incl.
// the end token, and the guide target index (-1 if the trie ran out).
struct GreedyResult {
  std::vector<int> tokens;
  int target = -1;
  float score = 0.0f;  // sum of log-softmax(logits) over V of the chosen tokens
};
GreedyResult torch_novic_greedy(const runtime::NovicDecoderConfig& cfg, const NovicWeights& w,
                                const torch::Tensor& emb /* [F] */, const runtime::TokenTrie& trie);

// Writes dir/config.json (docs/novic.md schema: model, target_config with compact_unmap, vocab
// nouns / compact_tokens, plus `extra` merged at top level) and dir/model.safetensors (F32, the
// specs' order, no causality_mask). vocab.tokens must end with 0.
runtime::Result export_novic_decoder(const runtime::NovicDecoderConfig& cfg, const NovicWeights& w,
                                     const runtime::NovicVocab& vocab,
                                     const std::vector<int>& compact_unmap,
                                     const nlohmann::json& extra, const std::string& dir);

}  // namespace anomnovic::training
