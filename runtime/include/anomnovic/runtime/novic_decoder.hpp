// novic_decoder.hpp: the NOVIC token decoder (PrefixedIterDecoder, models.md §1.3-1.4) on our
// kernels, with a per-sequence KV cache, and NOVIC's generation (greedy and beam search with
// guide modes 'n', 'p', 'r' over a token trie, models.md §1.6-1.7).
//
//   auto cfg = parse_novic_decoder_config(dir + "/config.json");
//   auto st = SafeTensors::open(dir + "/model.safetensors");
//   auto dec = NovicDecoder::build(*cfg, *st, *pool, {.isa = best_isa(), .max_crops = 8});
//   auto trie = TokenTrie::build(noun_tokens, cfg->vocab_size, cfg->token_length);
//   NovicBeams out = (*dec)->make_output();                       // configure time
//   (*dec)->generate(embeds, n, {.k = 10, .guide = GuideMode::kPlain}, &*trie, &out);
//
// Contract:
// - Every size comes from the config and is checked against the checkpoint (check_tensors:
//   names, shapes, dtypes; the `causality_mask` buffer is accepted if present).
// - Forward math (models.md §1.4): e = normalize(embed) (L2, eps 1e-12); prefix = W_mlp e
//   reshaped [P, H]; tokens embedded with the tied logits_linear.weight rows; + learned
//   positions; L pre-norm layers without biases (LN eps from the config, no beta; exact GELU;
//   MHA with the prefix block fully visible and causal after it); final norm on the last
//   position; logits = W_tied x.
// - KV cache: one slot per sequence (max_crops * max_beams slots, each P + Cmax - 1 positions
//   per layer, K and V). The prefix is computed once per crop (one GEMM over all crops' prefix
//   rows); each step feeds one new position for all live sequences of all crops together (one
//   GEMM with M = number of live sequences). Beams that are re-parented get their parent's cache
//   rows copied into a second slot set (double buffering, swapped per step).
// - Generation (models.md §1.6): width K, temperature T, no length normalisation. Finished
//   beams emit only token 0 with log-prob 0; beams with score -inf are dead (never forwarded).
//   Step 1 forbids token 0 for beam 0. Top-K over the K*V candidates, sorted descending; ties
//   go to the lower flat index (parent * V + token). Mode 'p' adds the guide mask after the
//   log-softmax (log-probs of the full vocabulary), 'r' before it (renormalised over the
//   allowed tokens), 'n' has no guide. At most Cmax - 1 steps (as upstream); a beam still live
//   after the last step is returned without an end token. Greedy = beam search with K = 1
//   (argmax of logits + guide, first token not 0), which is what NOVIC's greedy computes.
//   Upstream's NaN case (mode 'r' with a dead beam, outputs.json beam_k10_gr+prompt5) is not
//   reproduced: dead beams stay -inf.
// - After build(), forward_*/generate() do not allocate, lock or throw (buffers are sized for
//   max_crops and max_beams at build time). generate() returns false on arguments beyond
//   those sizes; the lower-level calls clamp them.
#pragma once

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/kernels/kernels.hpp"
#include "anomnovic/runtime/arena.hpp"
#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/runtime/status.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::runtime {

struct NovicDecoderConfig {
  int embed_dim = 1024;   // F
  int hidden_dim = 512;   // H
  int num_heads = 8;      //
  int num_layers = 6;     // L
  int feedfwd_dim = 128;  // K (feed-forward width)
  int prefix_len = 4;     // P (mlp_seq_len)
  int vocab_size = 0;     // V (compact ids, 0 = end/pad)
  int token_length = 0;   // Cmax (longest target incl. its end token)
  float layer_norm_eps = 1e-5f;

  int max_positions() const noexcept { return prefix_len + token_length - 1; }
  int head_dim() const noexcept { return hidden_dim / num_heads; }
};

// Reads config.json in the schema of the novic-decoder fixture (docs/novic.md): required
// model.{embed_dim, hidden_dim, num_heads, num_layers, feedfwd_dim, mlp_seq_len} and
// target_config.{vocab_size, token_length}; model.layer_norm_eps optional (1e-5); the flags
// model.{layer_activation, layer_norm_first, layer_bias, logits_bias, weight_tying,
// strictly_causal}, when present, must be the only supported values (gelu, true, false, false,
// true, false). Other keys are ignored (the file also holds provenance and the vocabulary).
Expected<NovicDecoderConfig> parse_novic_decoder_config(const std::string& path);

// The model vocabulary of config.json: vocab.nouns[i] and vocab.compact_tokens[i] (each ending
// with the end token 0). Checked: same count, tokens in [0, vocab_size), length <= Cmax.
struct NovicVocab {
  std::vector<std::string> nouns;
  std::vector<std::vector<int>> tokens;
};
Expected<NovicVocab> parse_novic_vocab(const std::string& path, const NovicDecoderConfig& config);

// Every size read from the checkpoint's tensor shapes (F, H, P, L, K, V, Cmax); the head count
// is not in any shape and is given. Errors name the tensor (missing, bad rank, sizes that do
// not divide: embed_mlp rows by H, H by heads; pos rows < P + 1).
Expected<NovicDecoderConfig> infer_novic_decoder_config(const SafeTensors& st, int num_heads);

// The tensors the checkpoint must hold (upstream state_dict names, models.md §1.3), without the
// optional `causality_mask` buffer.
std::vector<TensorSpec> novic_decoder_tensor_specs(const NovicDecoderConfig& config);

// A trie over guide targets' compact token sequences (each ends with token 0). Node 0 is the
// root; a child reached by token 0 is a leaf naming the (first) target with that sequence.
class TokenTrie {
 public:
  // Errors: empty set, a token outside [0, vocab_size), a 0 before the end, no end token,
  // longer than max_len (Cmax).
  static Expected<TokenTrie> build(std::span<const std::vector<int>> targets, int vocab_size,
                                   int max_len);
  int num_nodes() const noexcept { return static_cast<int>(first_.size()); }
  int num_targets() const noexcept { return num_targets_; }
  // Children of a node in ascending token order.
  std::span<const int> child_tokens(int node) const noexcept {
    return {tokens_.data() + first_[node], static_cast<std::size_t>(count_[node])};
  }
  std::span<const int> child_nodes(int node) const noexcept {
    return {nodes_.data() + first_[node], static_cast<std::size_t>(count_[node])};
  }
  int child(int node, int token) const noexcept;                 // -1 if absent
  int target(int node) const noexcept { return target_[node]; }  // leaf: target index, else -1

 private:
  std::vector<int> first_, count_, target_;  // per node
  std::vector<int> tokens_, nodes_;          // children, grouped per node
  int num_targets_ = 0;
};

enum class GuideMode : int { kNone = 0, kPlain = 1 /* 'p' */, kRenorm = 2 /* 'r' */ };

struct GenerationConfig {
  int k = 10;  // beam width (1 = greedy)
  GuideMode guide = GuideMode::kPlain;
  float temperature = 1.0f;
};

// Generation results for up to max_crops embeddings, K beams each, sorted by score descending.
struct NovicBeams {
  int n = 0;                  // embeddings in the last generate()
  int k = 0;                  // beams per embedding
  int cmax = 0;               // columns per sequence
  std::vector<int> tokens;    // [n][k][cmax] compact ids, 0 after the end token
  std::vector<int> lengths;   // [n][k] tokens including the end token (if any)
  std::vector<float> scores;  // [n][k] sum of token log-probs incl. the end token; -inf: dead
  std::vector<float> probs;   // [n][k] exp(score)
  std::vector<int> targets;   // [n][k] guide target index of a finished guided beam, else -1
  const int* seq(int i, int b) const { return tokens.data() + (i * k + b) * cmax; }
};

struct NovicDecoderOptions {
  kernels::Isa isa = kernels::Isa::kScalar;
  int max_crops = 8;   // embeddings per generate() call
  int max_beams = 10;  // largest K
  Placement placement = Placement::kDynamic;
};

// Optional captures of one teacher-forced forward (each [S, H], S = P + n_tokens; prefix [P, H]).
struct NovicCapture {
  float* prefix = nullptr;
  float* input = nullptr;
  float* layers = nullptr;  // [L][S][H]
  float* final_norm = nullptr;
};

class NovicDecoder {
 public:
  // dir/config.json + dir/model.safetensors.
  static Expected<std::unique_ptr<NovicDecoder>> load(const std::string& dir, WorkerPool& pool,
                                                      const NovicDecoderOptions& options);
  static Expected<std::unique_ptr<NovicDecoder>> build(const NovicDecoderConfig& config,
                                                       const SafeTensors& weights, WorkerPool& pool,
                                                       const NovicDecoderOptions& options);

  const NovicDecoderConfig& config() const noexcept { return config_; }
  const NovicDecoderOptions& options() const noexcept { return options_; }
  // An output sized for max_crops x max_beams (allocates: call at configure time).
  NovicBeams make_output() const;

  // Generation for n embeddings [n][F] (n <= max_crops, k <= max_beams). guide may be null only
  // with GuideMode::kNone. Returns false (and writes nothing) on arguments out of range.
  bool generate(const float* embeds, int n, const GenerationConfig& gen, const TokenTrie* guide,
                NovicBeams* out) noexcept;

  // --- lower level (tests, tools) ------------------------------------------------------
  // Teacher-forced full recompute (no cache, all positions at once): sequence = prefix +
  // tokens[0..n_tokens), n_tokens <= Cmax - 1. logits [n_tokens + 1][V]: row c predicts token c
  // from position P-1+c (final norm applied to every position).
  void forward_full(const float* embed, const int* tokens, int n_tokens, float* logits,
                    const NovicCapture* capture = nullptr) noexcept;
  // KV-cached steps: prefill computes the prefix of n crops into cache slots slots[i] and the
  // logits of position P-1 (logits() rows 0..n-1). step feeds token tokens[i] at `position`
  // (>= P) to the sequence in slot slots[i] (its cache must hold positions [0, position)) and
  // writes logits() rows 0..n-1. Slots index the current cache set, [0, max_crops*max_beams).
  void prefill(const float* embeds, int n, const int* slots) noexcept;
  void step(int n, const int* slots, const int* tokens, int position) noexcept;
  // Copies positions [0, n_positions) of slot src (current set) to slot dst (other set); then
  // swap_caches() makes the other set current.
  void copy_cache(int src, int dst, int n_positions) noexcept;
  void swap_caches() noexcept { cur_ ^= 1; }
  const float* logits() const noexcept { return logits_; }

 private:
  NovicDecoder() = default;
  void run_layers(int n_items, int rows_per_item, int pos0, float* const* kc, float* const* vc,
                  const NovicCapture* capture, int capture_stride) noexcept;
  void final_logits(const float* rows, std::ptrdiff_t ld, int n) noexcept;
  void gemm(const float* a, int lda, const float* packed, float* c, int ldc, int m, int n, int k,
            kernels::Activation act, const float* residual) noexcept;

  NovicDecoderConfig config_;
  NovicDecoderOptions options_;
  WorkerPool* pool_ = nullptr;
  const kernels::KernelTable* table_ = nullptr;
  AlignedBuffer params_;
  Arena arena_;
  // parameters
  const float* w_mlp_ = nullptr;     // packed [F -> P*H]
  const float* w_tied_ = nullptr;    // [V][H] unpacked (token embedding)
  const float* w_logits_ = nullptr;  // packed [H -> V]
  const float* pos_ = nullptr;       // [Smax][H]
  const float* final_norm_ = nullptr;
  struct Layer {
    const float *norm1, *norm2, *qkv, *out, *fc1, *fc2;
  };
  std::vector<Layer> layers_;
  // activations
  int max_rows_ = 0;
  float* x_ = nullptr;                    // [rows][H]
  float* h_ = nullptr;                    // [rows][H]
  float* qkv_ = nullptr;                  // [rows][3H]
  float* attn_ = nullptr;                 // [rows][H]
  float* ff_ = nullptr;                   // [rows][K]
  float* logits_ = nullptr;               // [max(max_seq, Cmax)][V]
  float* embn_ = nullptr;                 // [max_crops][F]
  float* cache_[2] = {nullptr, nullptr};  // [slots][L][Smax][H] K then V per slot
  float* full_kv_ = nullptr;              // [2][L][Smax][H] for forward_full
  float* scratch_ = nullptr;              // per worker
  std::size_t scratch_stride_ = 0;
  int cur_ = 0;
  std::vector<float*> kptr_, vptr_;  // [max rows] per-item cache pointers (sized at build)
  // beam search state, sized at build
  struct BeamState;
  std::unique_ptr<BeamState> bs_;

 public:
  ~NovicDecoder();
};

}  // namespace anomnovic::runtime
