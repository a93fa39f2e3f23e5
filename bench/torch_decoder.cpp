// torch_decoder.cpp: see torch_decoder.hpp.
#include "torch_decoder.hpp"

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include <algorithm>
#include <cmath>

namespace anomnovic::bench {

runtime::Expected<TorchNovic> TorchNovic::load(const runtime::NovicDecoderConfig& c,
                                               const runtime::SafeTensors& st) {
  TorchNovic t;
  t.c_ = c;
  for (const runtime::TensorSpec& s : runtime::novic_decoder_tensor_specs(c)) {
    torch::Tensor v = torch::empty(std::vector<int64_t>(s.shape.begin(), s.shape.end()));
    if (auto r = st.read_f32(s.name, s.shape, v.data_ptr<float>()); !r) return r.error();
    t.w_.emplace(s.name, v);
  }
  const int S = c.max_positions(), P = c.prefix_len;
  t.mask_ = torch::zeros({S, S});
  auto m = t.mask_.accessor<float, 2>();
  for (int i = 0; i < S; ++i)
    for (int j = 0; j < S; ++j)
      if (j > std::max(i, P - 1)) m[i][j] = -INFINITY;
  return t;
}

torch::Tensor TorchNovic::last_logits(const torch::Tensor& prefix,
                                      const torch::Tensor& tokens) const {
  namespace F = torch::nn::functional;
  const int64_t N = prefix.size(0), H = c_.hidden_dim, heads = c_.num_heads, hd = H / heads;
  const torch::Tensor& tok = w_.at("logits_linear.weight");
  torch::Tensor x =
      tokens.size(1) > 0 ? torch::cat({prefix, F::embedding(tokens, tok)}, 1) : prefix;
  const int64_t S = x.size(1);
  x = x + w_.at("pos_embedding.embedding.weight").slice(0, 0, S);
  const torch::Tensor mask = mask_.slice(0, 0, S).slice(1, 0, S);
  auto ln = [&](const torch::Tensor& v, const std::string& name) {
    return F::layer_norm(v,
                         F::LayerNormFuncOptions({H}).weight(w_.at(name)).eps(c_.layer_norm_eps));
  };
  for (int l = 0; l < c_.num_layers; ++l) {
    const std::string p = "transformer.layers." + std::to_string(l) + ".";
    torch::Tensor qkv = F::linear(ln(x, p + "norm1.weight"), w_.at(p + "self_attn.in_proj_weight"))
                            .reshape({N, S, 3, heads, hd})
                            .permute({2, 0, 3, 1, 4});
    torch::Tensor a = torch::softmax(
        torch::matmul(qkv[0], qkv[1].transpose(-2, -1)) / std::sqrt(double(hd)) + mask, -1);
    a = torch::matmul(a, qkv[2]).transpose(1, 2).reshape({N, S, H});
    x = x + F::linear(a, w_.at(p + "self_attn.out_proj.weight"));
    x = x + F::linear(F::gelu(F::linear(ln(x, p + "norm2.weight"), w_.at(p + "linear1.weight"))),
                      w_.at(p + "linear2.weight"));
  }
  return torch::matmul(ln(x.select(1, S - 1), "transformer.norm.weight"), tok.t());
}

std::vector<std::vector<int>> TorchNovic::beam_search(const torch::Tensor& embeds, int K,
                                                      const runtime::TokenTrie& trie) const {
  namespace F = torch::nn::functional;
  const int64_t n = embeds.size(0), V = c_.vocab_size, P = c_.prefix_len;
  const torch::Tensor prefix =
      F::linear(F::normalize(embeds, F::NormalizeFuncOptions().dim(-1).eps(1e-12)),
                w_.at("embed_mlp.mlp.0.weight"))
          .reshape({n, P, c_.hidden_dim});
  const std::size_t NB = static_cast<std::size_t>(n) * K;
  std::vector<float> score(NB, -INFINITY);
  std::vector<char> done(NB, 1);
  std::vector<std::vector<int>> hist(NB);
  std::vector<int> node(NB, 0);
  for (int64_t i = 0; i < n; ++i) score[i * K] = 0, done[i * K] = 0;
  for (int step = 1; step < c_.token_length; ++step) {
    std::vector<int64_t> live, crop;
    for (std::size_t b = 0; b < NB; ++b)
      if (!done[b] && score[b] > -INFINITY) live.push_back(b), crop.push_back(b / K);
    if (live.empty()) break;
    torch::Tensor toks = torch::empty({static_cast<int64_t>(live.size()), step - 1}, torch::kLong);
    auto ta = toks.accessor<int64_t, 2>();
    for (std::size_t r = 0; r < live.size(); ++r)
      for (int t = 0; t < step - 1; ++t) ta[r][t] = hist[live[r]][t];
    const torch::Tensor lp =
        torch::log_softmax(last_logits(prefix.index_select(0, torch::tensor(crop)), toks), -1);
    torch::Tensor cand = torch::full({static_cast<int64_t>(NB), V}, -INFINITY);
    torch::Tensor guide = torch::full({static_cast<int64_t>(live.size()), V}, -INFINITY);
    auto g = guide.accessor<float, 2>();
    for (std::size_t r = 0; r < live.size(); ++r) {
      for (int t : trie.child_tokens(node[live[r]])) g[r][t] = 0.0f;
      if (step == 1) g[r][0] = -INFINITY;
    }
    torch::Tensor sc = torch::tensor(std::vector<float>(score.begin(), score.end()));
    cand.index_copy_(0, torch::tensor(live),
                     lp + guide + sc.index_select(0, torch::tensor(live)).unsqueeze(1));
    auto ca = cand.accessor<float, 2>();
    for (std::size_t b = 0; b < NB; ++b)
      if (done[b] && score[b] > -INFINITY) ca[b][0] = score[b];
    const auto top = torch::topk(cand.view({n, K * V}), K, 1);
    auto vals = std::get<0>(top).accessor<float, 2>();
    auto idx = std::get<1>(top).accessor<int64_t, 2>();
    std::vector<float> s2(NB);
    std::vector<char> d2(NB);
    std::vector<std::vector<int>> h2(NB);
    std::vector<int> n2(NB);
    bool all_done = true;
    for (int64_t i = 0; i < n; ++i) {
      for (int k = 0; k < K; ++k) {
        const std::size_t b = i * K + k, parent = i * K + idx[i][k] / V;
        const int t = static_cast<int>(idx[i][k] % V);
        s2[b] = vals[i][k];
        h2[b] = hist[parent];
        d2[b] = done[parent] || t == 0 || s2[b] == -INFINITY;
        n2[b] = done[parent] ? node[parent] : trie.child(node[parent], t);
        if (!done[parent]) h2[b].push_back(t);
        all_done = all_done && d2[b];
      }
    }
    score.swap(s2), done.swap(d2), hist.swap(h2), node.swap(n2);
    if (all_done) break;
  }
  std::vector<std::vector<int>> best(n);
  for (int64_t i = 0; i < n; ++i) {
    for (int t : hist[i * K])
      if (t != 0) best[i].push_back(t);
  }
  return best;
}

int trie_target(const runtime::TokenTrie& trie, const std::vector<int>& tokens) {
  int node = 0;
  for (int t : tokens) {
    node = trie.child(node, t);
    if (node < 0) return -1;
  }
  const int leaf = trie.child(node, 0);
  return leaf < 0 ? -1 : trie.target(leaf);
}

}  // namespace anomnovic::bench
#endif
