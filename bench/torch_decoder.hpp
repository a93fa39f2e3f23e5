// torch_decoder.hpp: the libtorch baseline of the NOVIC decoder that `bench tower --decoder` and
// `bench pipeline --classifier` share: NOVIC's PrefixedIterDecoder and its guided ('p') beam
// search written in libtorch ops the way NOVIC's own code runs it (embedding_decoder.py: every
// step recomputes the whole sequence of every live beam, no KV cache), on the weights our
// NovicDecoder reads.
#pragma once

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include <torch/torch.h>

#include <map>
#include <string>
#include <vector>

#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::bench {

class TorchNovic {
 public:
  // Reads every tensor of novic_decoder_tensor_specs(c) from st.
  static runtime::Expected<TorchNovic> load(const runtime::NovicDecoderConfig& c,
                                            const runtime::SafeTensors& st);

  // Logits [N, V] of the last position of prefix [N, P, H] + tokens [N, n] (int64).
  torch::Tensor last_logits(const torch::Tensor& prefix, const torch::Tensor& tokens) const;

  // Beam search (width K, guide 'p' over trie, temperature 1) for n embeddings [n, F]: the top-1
  // token sequence per crop, without end tokens.
  std::vector<std::vector<int>> beam_search(const torch::Tensor& embeds, int K,
                                            const runtime::TokenTrie& trie) const;

 private:
  runtime::NovicDecoderConfig c_;
  std::map<std::string, torch::Tensor> w_;
  torch::Tensor mask_;
};

// The guide target (trie leaf) a token sequence without end tokens reaches; -1 if none.
int trie_target(const runtime::TokenTrie& trie, const std::vector<int>& tokens);

}  // namespace anomnovic::bench
#endif
