// novic_decoder.cpp: NOVIC PrefixedIterDecoder forward (full and KV-cached) and generation.
// Per layer, for M rows of n items: LN1 -> qkv GEMM -> K/V rows into each item's cache ->
// attention per (item, head) over the cache -> out-proj GEMM (+x) -> LN2 -> fc1 GEMM (GELU) ->
// fc2 GEMM (+x). GEMMs and attention are tiled over the worker pool.
#include "anomnovic/runtime/novic_decoder.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#include "../src/json_config.hpp"
#include "anomnovic/runtime/graph.hpp"

namespace anomnovic::runtime {
namespace {

using kernels::Activation;
using kernels::KernelTable;

constexpr float kNegInf = -std::numeric_limits<float>::infinity();
// Below these multiply-accumulate counts a GEMM / an attention call runs on the calling thread.
constexpr double kInlineGemmMacs = 1 << 20;
constexpr double kInlineAttentionMacs = 1 << 18;

std::size_t round_up16(std::size_t n) { return (n + 15) / 16 * 16; }
int ceil_div(int a, int b) { return (a + b - 1) / b; }

struct GemmJob {
  const KernelTable* t;
  kernels::GemmParams p;
  int tile_m, tile_n, tiles_n;
  float* scratch;
  std::size_t scratch_stride;
};

void gemm_tile(void* ctx, int tile, int worker) noexcept {
  const GemmJob& j = *static_cast<const GemmJob*>(ctx);
  const int tm = tile / j.tiles_n, tn = tile % j.tiles_n;
  const int m0 = tm * j.tile_m, m1 = std::min(j.p.m, m0 + j.tile_m);
  const int n0 = tn * j.tile_n, n1 = std::min(j.p.n, n0 + j.tile_n);
  if (m0 >= m1 || n0 >= n1) return;
  j.t->gemm(j.p, m0, m1, n0, n1, j.scratch + j.scratch_stride * worker);
}

struct AttnJob {
  const KernelTable* t;
  int heads, head_dim, hidden, rows, pos0, prefix, smax, layer;
  float scale;
  const float* qkv;
  float* const* kc;
  float* const* vc;
  float* out;
  float* scratch;
  std::size_t scratch_stride;
};

void attn_tile(void* ctx, int tile, int worker) noexcept {
  const AttnJob& j = *static_cast<const AttnJob*>(ctx);
  const int item = tile / j.heads, head = tile % j.heads;
  const std::ptrdiff_t layer_off = static_cast<std::ptrdiff_t>(j.layer) * j.smax * j.hidden;
  kernels::AttentionParams a;
  a.n_q = j.rows;
  a.n_kv = j.pos0 + j.rows;
  a.head_dim = j.head_dim;
  a.scale = j.scale;
  a.q = j.qkv + static_cast<std::ptrdiff_t>(item) * j.rows * 3 * j.hidden + head * j.head_dim;
  a.ldq = 3 * j.hidden;
  a.k = j.kc[item] + layer_off + head * j.head_dim;
  a.ldk = j.hidden;
  a.v = j.vc[item] + layer_off + head * j.head_dim;
  a.ldv = j.hidden;
  a.o = j.out + static_cast<std::ptrdiff_t>(item) * j.rows * j.hidden + head * j.head_dim;
  a.ldo = j.hidden;
  a.mask = kernels::AttentionMask::kCausalPrefix;
  a.prefix = j.prefix;
  a.kv_offset = j.pos0;
  j.t->attention(a, 0, j.rows, j.scratch + j.scratch_stride * worker);
}

bool json_flag_is(const nlohmann::json& model, const char* key, const nlohmann::json& want,
                  json_config::Reader& r) {
  auto it = model.find(key);
  if (it == model.end()) return true;
  if (*it != want) {
    r.fail(std::string("model.") + key,
           "unsupported value " + it->dump() + ", expected " + want.dump());
    return false;
  }
  return true;
}

// Top-K insertion buffer, sorted descending; a tie keeps the earlier-inserted entry first.
struct TopK {
  float* val;
  int* idx;
  int k;
  int count;
  void insert(float v, int i) noexcept {
    if (count == k && !(v > val[k - 1])) return;
    int p = count < k ? count : k - 1;
    while (p > 0 && val[p - 1] < v) {
      val[p] = val[p - 1];
      idx[p] = idx[p - 1];
      --p;
    }
    val[p] = v;
    idx[p] = i;
    if (count < k) ++count;
  }
};

}  // namespace

// ---- config ---------------------------------------------------------------------------------

Expected<NovicDecoderConfig> parse_novic_decoder_config(const std::string& path) {
  auto root = json_config::read_object(path);
  if (!root) return root.error();
  json_config::Reader r(*root, path);
  NovicDecoderConfig c;
  c.embed_dim = r.get_int("model.embed_dim", 1, 1 << 16);
  c.hidden_dim = r.get_int("model.hidden_dim", 1, 1 << 16);
  c.num_heads = r.get_int("model.num_heads", 1, 1024);
  c.num_layers = r.get_int("model.num_layers", 1, 256);
  c.feedfwd_dim = r.get_int("model.feedfwd_dim", 1, 1 << 18);
  c.prefix_len = r.get_int("model.mlp_seq_len", 1, 1024);
  c.vocab_size = r.get_int("target_config.vocab_size", 2, 1 << 24);
  c.token_length = r.get_int("target_config.token_length", 2, 1024);
  if (r.ok() && root->at("model").contains("layer_norm_eps")) {
    c.layer_norm_eps = static_cast<float>(r.get_number("model.layer_norm_eps", 1e-12, 1e-1));
  }
  if (r.ok()) {
    const nlohmann::json& m = root->at("model");
    json_flag_is(m, "layer_activation", "gelu", r) &&
        json_flag_is(m, "layer_norm_first", true, r) && json_flag_is(m, "layer_bias", false, r) &&
        json_flag_is(m, "logits_bias", false, r) && json_flag_is(m, "weight_tying", true, r) &&
        json_flag_is(m, "strictly_causal", false, r);
  }
  if (r.ok() && c.hidden_dim % c.num_heads != 0) {
    r.fail("model.num_heads", "hidden_dim " + std::to_string(c.hidden_dim) +
                                  " is not a multiple of num_heads " + std::to_string(c.num_heads));
  }
  if (r.ok() && root->at("model").contains("head_dim")) {
    const int hd = r.get_int("model.head_dim", 1, 1 << 16);
    if (r.ok() && hd != c.head_dim()) {
      r.fail("model.head_dim", "expected hidden_dim / num_heads = " + std::to_string(c.head_dim()) +
                                   ", got " + std::to_string(hd));
    }
  }
  if (!r.ok()) return r.error();
  return c;
}

Expected<NovicVocab> parse_novic_vocab(const std::string& path, const NovicDecoderConfig& c) {
  auto root = json_config::read_object(path);
  if (!root) return root.error();
  auto fail = [&](const std::string& field, const std::string& msg) {
    return make_error(Status::kParseError, path + ": field '" + field + "': " + msg);
  };
  auto v = root->find("vocab");
  if (v == root->end() || !v->is_object()) return fail("vocab", "missing or not an object");
  auto nouns = v->find("nouns");
  auto toks = v->find("compact_tokens");
  if (nouns == v->end() || !nouns->is_array()) return fail("vocab.nouns", "missing or not a list");
  if (toks == v->end() || !toks->is_array()) {
    return fail("vocab.compact_tokens", "missing or not a list");
  }
  if (nouns->size() != toks->size()) {
    return fail("vocab.compact_tokens", "expected " + std::to_string(nouns->size()) +
                                            " entries (one per noun), got " +
                                            std::to_string(toks->size()));
  }
  NovicVocab out;
  for (std::size_t i = 0; i < nouns->size(); ++i) {
    const std::string f = "vocab.compact_tokens[" + std::to_string(i) + "]";
    if (!(*nouns)[i].is_string())
      return fail("vocab.nouns[" + std::to_string(i) + "]", "not a string");
    out.nouns.push_back((*nouns)[i].get<std::string>());
    const nlohmann::json& t = (*toks)[i];
    if (!t.is_array()) return fail(f, "not a list");
    std::vector<int> seq;
    for (const auto& e : t) {
      if (!e.is_number_integer()) return fail(f, "expected integers, got " + e.dump());
      const std::int64_t id = e.get<std::int64_t>();
      if (id < 0 || id >= c.vocab_size) {
        return fail(f, "token " + std::to_string(id) +
                           " outside [0, vocab_size = " + std::to_string(c.vocab_size) + ")");
      }
      seq.push_back(static_cast<int>(id));
    }
    if (static_cast<int>(seq.size()) > c.token_length) {
      return fail(f, "length " + std::to_string(seq.size()) + " exceeds token_length " +
                         std::to_string(c.token_length));
    }
    out.tokens.push_back(std::move(seq));
  }
  return out;
}

Expected<NovicDecoderConfig> infer_novic_decoder_config(const SafeTensors& st, int num_heads) {
  auto shape2 = [&](const std::string& name, std::int64_t* r, std::int64_t* c) -> Result {
    const TensorInfo* t = st.find(name);
    if (t == nullptr)
      return make_error(Status::kNotFound, st.path() + ": tensor '" + name + "' missing");
    if (t->shape.size() != 2) {
      return make_error(Status::kShapeMismatch, st.path() + ": tensor '" + name +
                                                    "': expected rank 2, got rank " +
                                                    std::to_string(t->shape.size()));
    }
    *r = t->shape[0];
    *c = t->shape[1];
    return {};
  };
  std::int64_t mlp_r = 0, f = 0, v = 0, h = 0, pos_r = 0, pos_c = 0, k = 0, k_c = 0;
  if (auto r = shape2("embed_mlp.mlp.0.weight", &mlp_r, &f); !r) return r.error();
  if (auto r = shape2("logits_linear.weight", &v, &h); !r) return r.error();
  if (auto r = shape2("pos_embedding.embedding.weight", &pos_r, &pos_c); !r) return r.error();
  if (auto r = shape2("transformer.layers.0.linear1.weight", &k, &k_c); !r) return r.error();
  int layers = 0;
  while (st.find("transformer.layers." + std::to_string(layers) + ".linear1.weight") != nullptr) {
    ++layers;
  }
  if (h <= 0 || mlp_r % h != 0 || num_heads < 1 || h % num_heads != 0) {
    return make_error(Status::kShapeMismatch,
                      st.path() + ": embed_mlp.mlp.0.weight rows " + std::to_string(mlp_r) +
                          " must be a multiple of hidden " + std::to_string(h) +
                          " (logits_linear.weight columns), and hidden of num_heads " +
                          std::to_string(num_heads));
  }
  NovicDecoderConfig c;
  c.embed_dim = static_cast<int>(f);
  c.hidden_dim = static_cast<int>(h);
  c.num_heads = num_heads;
  c.num_layers = layers;
  c.feedfwd_dim = static_cast<int>(k);
  c.prefix_len = static_cast<int>(mlp_r / h);
  c.vocab_size = static_cast<int>(v);
  c.token_length = static_cast<int>(pos_r - c.prefix_len + 1);
  if (c.token_length < 2) {
    return make_error(
        Status::kShapeMismatch,
        st.path() + ": pos_embedding.embedding.weight rows " + std::to_string(pos_r) +
            " must be at least prefix length + 1 = " + std::to_string(c.prefix_len + 1));
  }
  std::vector<TensorSpec> specs = novic_decoder_tensor_specs(c);
  if (st.find("causality_mask") != nullptr) {  // the optional buffer
    specs.push_back({"causality_mask", {c.max_positions(), c.max_positions()}});
  }
  if (auto r = check_tensors(st, specs); !r) return r.error();
  return c;
}

std::vector<TensorSpec> novic_decoder_tensor_specs(const NovicDecoderConfig& c) {
  const std::int64_t H = c.hidden_dim;
  std::vector<TensorSpec> s;
  s.push_back({"embed_mlp.mlp.0.weight", {std::int64_t{c.prefix_len} * H, c.embed_dim}});
  s.push_back({"logits_linear.weight", {c.vocab_size, H}});
  s.push_back({"pos_embedding.embedding.weight", {c.max_positions(), H}});
  for (int i = 0; i < c.num_layers; ++i) {
    const std::string p = "transformer.layers." + std::to_string(i) + ".";
    s.push_back({p + "self_attn.in_proj_weight", {3 * H, H}});
    s.push_back({p + "self_attn.out_proj.weight", {H, H}});
    s.push_back({p + "linear1.weight", {c.feedfwd_dim, H}});
    s.push_back({p + "linear2.weight", {H, c.feedfwd_dim}});
    s.push_back({p + "norm1.weight", {H}});
    s.push_back({p + "norm2.weight", {H}});
  }
  s.push_back({"transformer.norm.weight", {H}});
  return s;
}

// ---- trie -----------------------------------------------------------------------------------

Expected<TokenTrie> TokenTrie::build(std::span<const std::vector<int>> targets, int vocab_size,
                                     int max_len) {
  if (targets.empty()) return make_error(Status::kInvalidArgument, "token trie: no guide targets");
  // Build with per-node child lists, then flatten with children in ascending token order.
  std::vector<std::vector<std::pair<int, int>>> kids(1);
  std::vector<int> target(1, -1);
  for (std::size_t g = 0; g < targets.size(); ++g) {
    const std::vector<int>& seq = targets[g];
    const std::string where = "token trie: guide target " + std::to_string(g);
    if (seq.empty() || seq.back() != 0) {
      return make_error(Status::kInvalidArgument, where + ": must end with the end token 0");
    }
    if (static_cast<int>(seq.size()) > max_len) {
      return make_error(Status::kInvalidArgument, where + ": length " + std::to_string(seq.size()) +
                                                      " exceeds token_length " +
                                                      std::to_string(max_len));
    }
    int node = 0;
    for (std::size_t i = 0; i < seq.size(); ++i) {
      const int t = seq[i];
      if (t < 0 || t >= vocab_size) {
        return make_error(Status::kInvalidArgument, where + ": token " + std::to_string(t) +
                                                        " outside [0, " +
                                                        std::to_string(vocab_size) + ")");
      }
      if (t == 0 && i + 1 != seq.size()) {
        return make_error(Status::kInvalidArgument, where + ": end token 0 before the end");
      }
      int next = -1;
      for (const auto& [tok, child] : kids[node]) {
        if (tok == t) next = child;
      }
      if (next < 0) {
        next = static_cast<int>(kids.size());
        kids[node].push_back({t, next});
        kids.emplace_back();
        target.push_back(-1);
      }
      node = next;
    }
    if (target[node] < 0) target[node] = static_cast<int>(g);
  }
  TokenTrie trie;
  trie.num_targets_ = static_cast<int>(targets.size());
  trie.target_ = std::move(target);
  for (auto& k : kids) {
    std::sort(k.begin(), k.end());
    trie.first_.push_back(static_cast<int>(trie.tokens_.size()));
    trie.count_.push_back(static_cast<int>(k.size()));
    for (const auto& [tok, child] : k) {
      trie.tokens_.push_back(tok);
      trie.nodes_.push_back(child);
    }
  }
  return trie;
}

int TokenTrie::child(int node, int token) const noexcept {
  const std::span<const int> t = child_tokens(node);
  const auto it = std::lower_bound(t.begin(), t.end(), token);
  if (it == t.end() || *it != token) return -1;
  return nodes_[first_[node] + static_cast<int>(it - t.begin())];
}

// ---- decoder --------------------------------------------------------------------------------

struct NovicDecoder::BeamState {
  // [2][max_seq] double-buffered per-beam state; beam i of crop c is c * max_beams + i.
  std::vector<float> score[2];
  std::vector<std::uint8_t> fin[2];  // finished or dead
  std::vector<int> node[2];
  std::vector<int> len[2];
  std::vector<int> hist[2];  // [max_seq][cmax]
  std::vector<int> row_of;   // logits row of a live beam this step, -1 if none
  std::vector<int> live_slots, live_tokens;
  std::vector<float> top_val;
  std::vector<int> top_idx;
};

NovicDecoder::~NovicDecoder() = default;

Expected<std::unique_ptr<NovicDecoder>> NovicDecoder::load(const std::string& dir, WorkerPool& pool,
                                                           const NovicDecoderOptions& options) {
  auto config = parse_novic_decoder_config(dir + "/config.json");
  if (!config) return config.error();
  auto weights = SafeTensors::open(dir + "/model.safetensors");
  if (!weights) return weights.error();
  return build(*config, *weights, pool, options);
}

Expected<std::unique_ptr<NovicDecoder>> NovicDecoder::build(const NovicDecoderConfig& c,
                                                            const SafeTensors& st, WorkerPool& pool,
                                                            const NovicDecoderOptions& o) {
  if (!kernels::isa_supported(o.isa)) {
    return make_error(Status::kUnsupported, std::string("NOVIC decoder: ISA ") +
                                                kernels::to_string(o.isa) +
                                                " is not supported by this CPU");
  }
  if (o.max_crops < 1 || o.max_crops > 4096 || o.max_beams < 1 || o.max_beams > 1024) {
    return make_error(Status::kInvalidArgument,
                      "NOVIC decoder: max_crops must be in [1, 4096] and max_beams in [1, 1024], "
                      "got " +
                          std::to_string(o.max_crops) + " and " + std::to_string(o.max_beams));
  }
  if (c.hidden_dim % c.num_heads != 0) {
    return make_error(Status::kInvalidArgument,
                      "NOVIC decoder: hidden_dim not a multiple of heads");
  }
  std::vector<TensorSpec> specs = novic_decoder_tensor_specs(c);
  if (st.find("causality_mask") != nullptr) {
    specs.push_back({"causality_mask", {c.max_positions(), c.max_positions()}});
  }
  if (auto r = check_tensors(st, specs); !r) return r.error();

  const KernelTable& t = kernels::kernel_table(o.isa);
  const int F = c.embed_dim, H = c.hidden_dim, P = c.prefix_len, V = c.vocab_size;
  const int K = c.feedfwd_dim, L = c.num_layers, S = c.max_positions();

  std::unique_ptr<NovicDecoder> d(new NovicDecoder());
  d->config_ = c;
  d->options_ = o;
  d->pool_ = &pool;
  d->table_ = &t;

  // ---- parameters --------------------------------------------------------------------------
  ArenaPlan pp;
  const std::size_t o_mlp = pp.add<float>(t.gemm_packed_floats(P * H, F));
  const std::size_t o_tied = pp.add<float>(static_cast<std::size_t>(V) * H);
  const std::size_t o_logits = pp.add<float>(t.gemm_packed_floats(V, H));
  const std::size_t o_pos = pp.add<float>(static_cast<std::size_t>(S) * H);
  const std::size_t o_fnorm = pp.add<float>(H);
  struct LOff {
    std::size_t n1, n2, qkv, out, fc1, fc2;
  };
  std::vector<LOff> lo(L);
  for (auto& l : lo) {
    l.n1 = pp.add<float>(H);
    l.n2 = pp.add<float>(H);
    l.qkv = pp.add<float>(t.gemm_packed_floats(3 * H, H));
    l.out = pp.add<float>(t.gemm_packed_floats(H, H));
    l.fc1 = pp.add<float>(t.gemm_packed_floats(K, H));
    l.fc2 = pp.add<float>(t.gemm_packed_floats(H, K));
  }
  if (auto r = d->params_.allocate(pp.total_bytes()); !r) return r.error();
  float* base = d->params_.as<float>();
  auto at = [&](std::size_t off) { return base + off / sizeof(float); };
  std::vector<float> tmp;
  auto read = [&](const std::string& name, float* dst) -> Result {
    const TensorInfo* info = st.find(name);
    return st.read_f32(*info, dst);
  };
  auto pack = [&](const std::string& name, int n, int k, std::size_t off) -> Result {
    tmp.resize(static_cast<std::size_t>(n) * k);
    if (auto r = read(name, tmp.data()); !r) return r;
    t.gemm_pack_nt(tmp.data(), n, k, k, at(off));
    return {};
  };
  if (auto r = pack("embed_mlp.mlp.0.weight", P * H, F, o_mlp); !r) return r.error();
  if (auto r = read("logits_linear.weight", at(o_tied)); !r) return r.error();
  t.gemm_pack_nt(at(o_tied), V, H, H, at(o_logits));
  if (auto r = read("pos_embedding.embedding.weight", at(o_pos)); !r) return r.error();
  if (auto r = read("transformer.norm.weight", at(o_fnorm)); !r) return r.error();
  for (int i = 0; i < L; ++i) {
    const std::string p = "transformer.layers." + std::to_string(i) + ".";
    if (auto r = read(p + "norm1.weight", at(lo[i].n1)); !r) return r.error();
    if (auto r = read(p + "norm2.weight", at(lo[i].n2)); !r) return r.error();
    if (auto r = pack(p + "self_attn.in_proj_weight", 3 * H, H, lo[i].qkv); !r) return r.error();
    if (auto r = pack(p + "self_attn.out_proj.weight", H, H, lo[i].out); !r) return r.error();
    if (auto r = pack(p + "linear1.weight", K, H, lo[i].fc1); !r) return r.error();
    if (auto r = pack(p + "linear2.weight", H, K, lo[i].fc2); !r) return r.error();
    d->layers_.push_back(
        {at(lo[i].n1), at(lo[i].n2), at(lo[i].qkv), at(lo[i].out), at(lo[i].fc1), at(lo[i].fc2)});
  }
  d->w_mlp_ = at(o_mlp);
  d->w_tied_ = at(o_tied);
  d->w_logits_ = at(o_logits);
  d->pos_ = at(o_pos);
  d->final_norm_ = at(o_fnorm);

  // ---- activations ---------------------------------------------------------------------------
  const int max_seq = o.max_crops * o.max_beams;
  const int rows = std::max({max_seq, o.max_crops * P, S});
  d->max_rows_ = rows;
  std::size_t scratch = 0;
  for (int k : {F, H, K}) scratch = std::max(scratch, t.gemm_scratch_floats(kGemmMaxTileM, k));
  scratch = std::max(scratch, t.attention_scratch_floats(S, S, c.head_dim()));
  d->scratch_stride_ = round_up16(scratch);
  const std::size_t slot_floats = 2 * static_cast<std::size_t>(L) * S * H;
  const std::size_t R = static_cast<std::size_t>(rows);
  ArenaPlan ap;
  const std::size_t a_x = ap.add<float>(R * H);
  const std::size_t a_h = ap.add<float>(R * H);
  const std::size_t a_qkv = ap.add<float>(R * 3 * H);
  const std::size_t a_attn = ap.add<float>(R * H);
  const std::size_t a_ff = ap.add<float>(R * K);
  const std::size_t a_logits = ap.add<float>(R * V);
  const std::size_t a_emb = ap.add<float>(static_cast<std::size_t>(o.max_crops) * F);
  const std::size_t a_c0 = ap.add<float>(slot_floats * max_seq);
  const std::size_t a_c1 = ap.add<float>(slot_floats * max_seq);
  const std::size_t a_full = ap.add<float>(slot_floats);
  const std::size_t a_scr = ap.add<float>(d->scratch_stride_ * pool.size());
  if (auto r = d->arena_.reserve(ap); !r) return r.error();
  Arena& A = d->arena_;
  d->x_ = A.at<float>(a_x);
  d->h_ = A.at<float>(a_h);
  d->qkv_ = A.at<float>(a_qkv);
  d->attn_ = A.at<float>(a_attn);
  d->ff_ = A.at<float>(a_ff);
  d->logits_ = A.at<float>(a_logits);
  d->embn_ = A.at<float>(a_emb);
  d->cache_[0] = A.at<float>(a_c0);
  d->cache_[1] = A.at<float>(a_c1);
  d->full_kv_ = A.at<float>(a_full);
  d->scratch_ = A.at<float>(a_scr);
  d->kptr_.resize(R);
  d->vptr_.resize(R);

  auto bs = std::make_unique<BeamState>();
  for (int s = 0; s < 2; ++s) {
    bs->score[s].resize(max_seq);
    bs->fin[s].resize(max_seq);
    bs->node[s].resize(max_seq);
    bs->len[s].resize(max_seq);
    bs->hist[s].resize(static_cast<std::size_t>(max_seq) * c.token_length);
  }
  bs->row_of.resize(max_seq);
  bs->live_slots.resize(max_seq);
  bs->live_tokens.resize(max_seq);
  bs->top_val.resize(o.max_beams);
  bs->top_idx.resize(o.max_beams);
  d->bs_ = std::move(bs);
  return d;
}

NovicBeams NovicDecoder::make_output() const {
  NovicBeams b;
  const std::size_t n = static_cast<std::size_t>(options_.max_crops) * options_.max_beams;
  b.cmax = config_.token_length;
  b.tokens.resize(n * b.cmax);
  b.lengths.resize(n);
  b.scores.resize(n);
  b.probs.resize(n);
  b.targets.resize(n);
  return b;
}

void NovicDecoder::gemm(const float* a, int lda, const float* packed, float* c, int ldc, int m,
                        int n, int k, Activation act, const float* residual) noexcept {
  const KernelTable& t = *table_;
  GemmJob j{&t, {}, 0, 0, 0, scratch_, scratch_stride_};
  j.p.m = m;
  j.p.n = n;
  j.p.k = k;
  j.p.a = a;
  j.p.lda = lda;
  j.p.packed_b = packed;
  j.p.residual = residual;
  j.p.ldr = residual != nullptr ? ldc : 0;
  j.p.c = c;
  j.p.ldc = ldc;
  j.p.act = act;
  // Small GEMMs run on the calling thread: a pool hand-off costs more than they do.
  const bool inline_run = pool_->size() == 1 || static_cast<double>(m) * n * k < kInlineGemmMacs;
  const int workers = inline_run ? 1 : pool_->size();
  j.tile_m = m <= kGemmMaxTileM ? m : (192 / t.gemm_mr) * t.gemm_mr;
  const int panels = ceil_div(n, t.gemm_nr);
  const int want_n = workers > 1 ? std::min(panels, 2 * workers) : 1;
  j.tile_n = ceil_div(panels, want_n) * t.gemm_nr;
  j.tiles_n = ceil_div(n, j.tile_n);
  const int tiles = ceil_div(m, j.tile_m) * j.tiles_n;
  if (inline_run) {
    for (int tile = 0; tile < tiles; ++tile) gemm_tile(&j, tile, 0);
    return;
  }
  pool_->run(&gemm_tile, &j, tiles, options_.placement);
}

void NovicDecoder::run_layers(int n_items, int rows_per_item, int pos0, float* const* kc,
                              float* const* vc, const NovicCapture* capture,
                              int capture_stride) noexcept {
  const KernelTable& t = *table_;
  const NovicDecoderConfig& c = config_;
  const int H = c.hidden_dim, K = c.feedfwd_dim, S = c.max_positions();
  const int M = n_items * rows_per_item;
  for (int l = 0; l < c.num_layers; ++l) {
    const Layer& w = layers_[l];
    t.layer_norm(x_, H, h_, H, M, H, w.norm1, nullptr, c.layer_norm_eps);
    gemm(h_, H, w.qkv, qkv_, 3 * H, M, 3 * H, H, Activation::kNone, nullptr);
    const std::ptrdiff_t loff = static_cast<std::ptrdiff_t>(l) * S * H;
    for (int i = 0; i < n_items; ++i) {
      for (int r = 0; r < rows_per_item; ++r) {
        const float* src = qkv_ + static_cast<std::ptrdiff_t>(i * rows_per_item + r) * 3 * H;
        const std::ptrdiff_t dst = loff + static_cast<std::ptrdiff_t>(pos0 + r) * H;
        std::memcpy(kc[i] + dst, src + H, sizeof(float) * H);
        std::memcpy(vc[i] + dst, src + 2 * H, sizeof(float) * H);
      }
    }
    AttnJob aj{&t,
               c.num_heads,
               c.head_dim(),
               H,
               rows_per_item,
               pos0,
               c.prefix_len,
               S,
               l,
               static_cast<float>(1.0 / std::sqrt(static_cast<double>(c.head_dim()))),
               qkv_,
               kc,
               vc,
               attn_,
               scratch_,
               scratch_stride_};
    const int tiles = n_items * c.num_heads;
    const double work =
        static_cast<double>(tiles) * rows_per_item * (pos0 + rows_per_item) * c.head_dim();
    if (pool_->size() == 1 || work < kInlineAttentionMacs) {
      for (int tile = 0; tile < tiles; ++tile) attn_tile(&aj, tile, 0);
    } else {
      pool_->run(&attn_tile, &aj, tiles, options_.placement);
    }
    gemm(attn_, H, w.out, x_, H, M, H, H, Activation::kNone, x_);
    t.layer_norm(x_, H, h_, H, M, H, w.norm2, nullptr, c.layer_norm_eps);
    gemm(h_, H, w.fc1, ff_, K, M, K, H, Activation::kGelu, nullptr);
    gemm(ff_, K, w.fc2, x_, H, M, H, K, Activation::kNone, x_);
    if (capture != nullptr && capture->layers != nullptr) {
      std::memcpy(capture->layers + static_cast<std::ptrdiff_t>(l) * capture_stride, x_,
                  sizeof(float) * M * H);
    }
  }
}

void NovicDecoder::final_logits(const float* rows, std::ptrdiff_t ld, int n) noexcept {
  const NovicDecoderConfig& c = config_;
  table_->layer_norm(rows, ld, h_, c.hidden_dim, n, c.hidden_dim, final_norm_, nullptr,
                     c.layer_norm_eps);
  gemm(h_, c.hidden_dim, w_logits_, logits_, c.vocab_size, n, c.vocab_size, c.hidden_dim,
       Activation::kNone, nullptr);
}

void NovicDecoder::prefill(const float* embeds, int n, const int* slots) noexcept {
  const NovicDecoderConfig& c = config_;
  const int F = c.embed_dim, H = c.hidden_dim, P = c.prefix_len;
  n = std::clamp(n, 0, options_.max_crops);
  if (n == 0) return;
  for (int i = 0; i < n; ++i) {
    const float* e = embeds + static_cast<std::ptrdiff_t>(i) * F;
    double ss = 0;
    for (int f = 0; f < F; ++f) ss += static_cast<double>(e[f]) * e[f];
    const float inv = static_cast<float>(1.0 / std::max(std::sqrt(ss), 1e-12));
    for (int f = 0; f < F; ++f) embn_[i * F + f] = e[f] * inv;
  }
  // [n, P*H] == [n*P, H]
  gemm(embn_, F, w_mlp_, x_, P * H, n, P * H, F, Activation::kNone, nullptr);
  for (int r = 0; r < n * P; ++r) table_->add(x_ + r * H, pos_ + (r % P) * H, x_ + r * H, H);
  const std::size_t slot_floats =
      2 * static_cast<std::size_t>(c.num_layers) * c.max_positions() * H;
  const std::size_t v_off = slot_floats / 2;
  for (int i = 0; i < n; ++i) {
    kptr_[i] = cache_[cur_] + slot_floats * slots[i];
    vptr_[i] = kptr_[i] + v_off;
  }
  run_layers(n, P, 0, kptr_.data(), vptr_.data(), nullptr, 0);
  final_logits(x_ + (P - 1) * H, static_cast<std::ptrdiff_t>(P) * H, n);
}

void NovicDecoder::step(int n, const int* slots, const int* tokens, int position) noexcept {
  const NovicDecoderConfig& c = config_;
  const int H = c.hidden_dim;
  n = std::clamp(n, 0, options_.max_crops * options_.max_beams);
  if (n == 0 || position < c.prefix_len || position >= c.max_positions()) return;
  const std::size_t slot_floats =
      2 * static_cast<std::size_t>(c.num_layers) * c.max_positions() * H;
  for (int i = 0; i < n; ++i) {
    table_->add(w_tied_ + static_cast<std::ptrdiff_t>(tokens[i]) * H, pos_ + position * H,
                x_ + i * H, H);
    kptr_[i] = cache_[cur_] + slot_floats * slots[i];
    vptr_[i] = kptr_[i] + slot_floats / 2;
  }
  run_layers(n, 1, position, kptr_.data(), vptr_.data(), nullptr, 0);
  final_logits(x_, H, n);
}

void NovicDecoder::copy_cache(int src, int dst, int n_positions) noexcept {
  const NovicDecoderConfig& c = config_;
  const std::size_t per_layer = static_cast<std::size_t>(c.max_positions()) * c.hidden_dim;
  const std::size_t slot_floats = 2 * c.num_layers * per_layer;
  const float* s = cache_[cur_] + slot_floats * src;
  float* d = cache_[cur_ ^ 1] + slot_floats * dst;
  const std::size_t n = static_cast<std::size_t>(n_positions) * c.hidden_dim;
  for (int part = 0; part < 2 * c.num_layers; ++part) {
    std::memcpy(d + part * per_layer, s + part * per_layer, sizeof(float) * n);
  }
}

void NovicDecoder::forward_full(const float* embed, const int* tokens, int n_tokens, float* logits,
                                const NovicCapture* capture) noexcept {
  const NovicDecoderConfig& c = config_;
  const int F = c.embed_dim, H = c.hidden_dim, P = c.prefix_len;
  n_tokens = std::clamp(n_tokens, 0, c.token_length - 1);
  const int S = P + n_tokens;
  double ss = 0;
  for (int f = 0; f < F; ++f) ss += static_cast<double>(embed[f]) * embed[f];
  const float inv = static_cast<float>(1.0 / std::max(std::sqrt(ss), 1e-12));
  for (int f = 0; f < F; ++f) embn_[f] = embed[f] * inv;
  gemm(embn_, F, w_mlp_, x_, P * H, 1, P * H, F, Activation::kNone, nullptr);
  if (capture != nullptr && capture->prefix != nullptr) {
    std::memcpy(capture->prefix, x_, sizeof(float) * P * H);
  }
  for (int r = 0; r < P; ++r) table_->add(x_ + r * H, pos_ + r * H, x_ + r * H, H);
  for (int i = 0; i < n_tokens; ++i) {
    table_->add(w_tied_ + static_cast<std::ptrdiff_t>(tokens[i]) * H, pos_ + (P + i) * H,
                x_ + (P + i) * H, H);
  }
  if (capture != nullptr && capture->input != nullptr) {
    std::memcpy(capture->input, x_, sizeof(float) * S * H);
  }
  float* kc = full_kv_;
  float* vc = full_kv_ + static_cast<std::size_t>(c.num_layers) * c.max_positions() * H;
  run_layers(1, S, 0, &kc, &vc, capture, S * H);
  table_->layer_norm(x_, H, h_, H, S, H, final_norm_, nullptr, c.layer_norm_eps);
  if (capture != nullptr && capture->final_norm != nullptr) {
    std::memcpy(capture->final_norm, h_, sizeof(float) * S * H);
  }
  gemm(h_ + (P - 1) * H, H, w_logits_, logits, c.vocab_size, n_tokens + 1, c.vocab_size, H,
       Activation::kNone, nullptr);
}

bool NovicDecoder::generate(const float* embeds, int n, const GenerationConfig& gen,
                            const TokenTrie* guide, NovicBeams* out) noexcept {
  const NovicDecoderConfig& c = config_;
  const int KB = options_.max_beams, K = gen.k, V = c.vocab_size, C = c.token_length;
  if (n < 1 || n > options_.max_crops || K < 1 || K > KB || out == nullptr ||
      !(gen.temperature > 0) || (gen.guide != GuideMode::kNone && guide == nullptr) ||
      out->tokens.size() < static_cast<std::size_t>(options_.max_crops) * KB * C) {
    return false;
  }
  BeamState& B = *bs_;
  const bool guided = gen.guide != GuideMode::kNone;
  const float inv_t = 1.0f / gen.temperature;
  int cur = 0;
  for (int cr = 0; cr < n; ++cr) {
    for (int b = 0; b < K; ++b) {
      const int i = cr * KB + b;
      B.score[cur][i] = b == 0 ? 0.0f : kNegInf;
      B.fin[cur][i] = b == 0 ? 0 : 1;
      B.node[cur][i] = 0;
      B.len[cur][i] = 0;
      std::fill_n(B.hist[cur].data() + static_cast<std::size_t>(i) * C, C, 0);
    }
    B.live_slots[cr] = cr * KB;
  }
  std::fill(B.row_of.begin(), B.row_of.end(), -1);
  prefill(embeds, n, B.live_slots.data());
  for (int cr = 0; cr < n; ++cr) B.row_of[cr * KB] = cr;

  const int steps = C - 1;
  for (int s = 1; s <= steps; ++s) {
    if (s >= 2) {
      int m = 0;
      std::fill(B.row_of.begin(), B.row_of.end(), -1);
      for (int cr = 0; cr < n; ++cr) {
        for (int b = 0; b < K; ++b) {
          const int i = cr * KB + b;
          if (B.fin[cur][i]) continue;
          B.row_of[i] = m;
          B.live_slots[m] = i;
          B.live_tokens[m] = B.hist[cur][static_cast<std::size_t>(i) * C + B.len[cur][i] - 1];
          ++m;
        }
      }
      if (m == 0) break;
      step(m, B.live_slots.data(), B.live_tokens.data(), c.prefix_len + s - 2);
    }
    const int nxt = cur ^ 1;
    bool any_live = false;
    for (int cr = 0; cr < n; ++cr) {
      TopK top{B.top_val.data(), B.top_idx.data(), K, 0};
      for (int b = 0; b < K; ++b) {
        const int i = cr * KB + b;
        const float sc = B.score[cur][i];
        if (B.fin[cur][i]) {
          if (sc > kNegInf) top.insert(sc, b * V);
          continue;
        }
        const float* row = logits_ + static_cast<std::ptrdiff_t>(B.row_of[i]) * V;
        std::span<const int> allowed;
        if (guided) allowed = guide->child_tokens(B.node[cur][i]);
        // log-sum-exp over the full vocabulary ('n', 'p') or over the allowed tokens ('r')
        float mx = kNegInf;
        double sum = 0;
        if (gen.guide == GuideMode::kRenorm) {
          for (int tok : allowed) mx = std::max(mx, row[tok] * inv_t);
          for (int tok : allowed) sum += std::exp(static_cast<double>(row[tok] * inv_t - mx));
        } else {
          for (int v = 0; v < V; ++v) mx = std::max(mx, row[v] * inv_t);
          for (int v = 0; v < V; ++v) sum += std::exp(static_cast<double>(row[v] * inv_t - mx));
        }
        const float lse = mx + static_cast<float>(std::log(sum));
        auto consider = [&](int tok) {
          if (s == 1 && b == 0 && tok == 0) return;
          top.insert(sc + (row[tok] * inv_t - lse), b * V + tok);
        };
        if (guided) {
          for (int tok : allowed) consider(tok);
        } else {
          for (int v = 0; v < V; ++v) consider(v);
        }
      }
      for (int j = 0; j < K; ++j) {
        const int dst = cr * KB + j;
        int* hd = B.hist[nxt].data() + static_cast<std::size_t>(dst) * C;
        if (j >= top.count) {  // dead beam: fewer finite candidates than K
          B.score[nxt][dst] = kNegInf;
          B.fin[nxt][dst] = 1;
          B.node[nxt][dst] = 0;
          B.len[nxt][dst] = 0;
          std::fill_n(hd, C, 0);
          continue;
        }
        const int parent = top.idx[j] / V, tok = top.idx[j] % V;
        const int src = cr * KB + parent;
        std::memcpy(hd, B.hist[cur].data() + static_cast<std::size_t>(src) * C, sizeof(int) * C);
        B.score[nxt][dst] = top.val[j];
        if (B.fin[cur][src]) {
          B.fin[nxt][dst] = 1;
          B.node[nxt][dst] = B.node[cur][src];
          B.len[nxt][dst] = B.len[cur][src];
          continue;
        }
        hd[B.len[cur][src]] = tok;
        B.len[nxt][dst] = B.len[cur][src] + 1;
        B.node[nxt][dst] = guided ? guide->child(B.node[cur][src], tok) : 0;
        const bool done = tok == 0 || !(top.val[j] > kNegInf);
        B.fin[nxt][dst] = done ? 1 : 0;
        if (!done) {
          any_live = true;
          if (s < steps) copy_cache(src, dst, c.prefix_len + s - 1);
        }
      }
    }
    swap_caches();
    cur = nxt;
    if (!any_live) break;
  }

  out->n = n;
  out->k = K;
  out->cmax = C;
  for (int cr = 0; cr < n; ++cr) {
    for (int b = 0; b < K; ++b) {
      const int i = cr * KB + b, o = cr * K + b;
      std::memcpy(out->tokens.data() + static_cast<std::size_t>(o) * C,
                  B.hist[cur].data() + static_cast<std::size_t>(i) * C, sizeof(int) * C);
      out->lengths[o] = B.len[cur][i];
      out->scores[o] = B.score[cur][i];
      out->probs[o] = std::exp(B.score[cur][i]);
      const bool ended = B.len[cur][i] > 0 &&
                         B.hist[cur][static_cast<std::size_t>(i) * C + B.len[cur][i] - 1] == 0;
      out->targets[o] = guided && ended && B.node[cur][i] >= 0 ? guide->target(B.node[cur][i]) : -1;
    }
  }
  return true;
}

}  // namespace anomnovic::runtime
