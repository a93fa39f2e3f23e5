// infer_decoder.cpp: `anomnovic infer decoder --model DIR --embeddings FILE.npy [--classes FILE]
// [--vocab FILE] [--mode p|r|greedy] [--beam K] [--json]`: the NOVIC token decoder
// (runtime/novic_decoder.hpp) on precomputed CLIP embeddings, float32 [N, F] .npy.
//
// Guide targets:
// - prompt-free (no --classes): the model's own noun list (config.json vocab.nouns /
//   vocab.compact_tokens);
// - prompted (--classes FILE, one class name per line, blank lines ignored): each name is
//   tokenized with the model's tokenizer (ClassTokenizer: --vocab, a CLIP BPE merges file, else
//   config.json "tokenizer" (BPE or SentencePiece), else DIR/bpe_simple_vocab_16e6.txt.gz) and
//   its ids mapped to compact ids through config.json target_config.compact_unmap (compact id ->
//   CLIP id; entry 0 is the end token). A name with a token the model does not know (or too long
//   for Cmax) is reported on stderr and skipped, as NOVIC does; no usable name is an error.
// Modes: p = beam search, guide mask after the log-softmax (NOVIC's default); r = renormalised
// over the allowed tokens; greedy = mode p with K = 1. Beams with score -inf (fewer guide
// continuations than K) are not reported.
// Output: a table (index, rank, noun, prob, score) on stdout, or with --json
// [{"index": i, "results": [{"noun", "prob", "score", "tokens": [compact ids, no end token]}]}].
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <nlohmann/json.hpp>
#include <unordered_map>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/component/cli.hpp"
#include "anomnovic/runtime/bpe_tokenizer.hpp"
#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/npy.hpp"

namespace anomnovic::component {
namespace {

struct InferDecoderArgs {
  std::string model;
  std::string embeddings;
  std::string classes;
  std::string vocab;
  std::string mode = "p";
  int beam = 10;
  bool json = false;
  RuntimeOptions rt;
};

int fail(const std::string& message) {
  std::fprintf(stderr, "anomnovic infer decoder: %s\n", message.c_str());
  return 1;
}

int infer_decoder(const InferDecoderArgs& a) {
  runtime::GenerationConfig gen;
  gen.k = a.beam;
  if (a.mode == "p") {
    gen.guide = runtime::GuideMode::kPlain;
  } else if (a.mode == "r") {
    gen.guide = runtime::GuideMode::kRenorm;
  } else if (a.mode == "greedy") {
    gen.guide = runtime::GuideMode::kPlain;
    gen.k = 1;
  } else {
    return fail("--mode: expected p, r or greedy, got '" + a.mode + "'");
  }
  if (gen.k < 1) return fail("--beam: expected >= 1, got " + std::to_string(gen.k));

  auto rt = resolve_runtime(a.rt);
  if (!rt) return fail(rt.error().message);

  const std::string config_path = a.model + "/config.json";
  auto cfg = runtime::parse_novic_decoder_config(config_path);
  if (!cfg) return fail(cfg.error().message);
  auto vocab = runtime::parse_novic_vocab(config_path, *cfg);
  if (!vocab) return fail(vocab.error().message);

  auto emb = runtime::read_npy_f32(a.embeddings);
  if (!emb) return fail(emb.error().message);
  if (emb->shape.size() != 2 || emb->shape[1] != cfg->embed_dim) {
    std::string got;
    for (std::size_t i = 0; i < emb->shape.size(); ++i) {
      got += (i ? ", " : "") + std::to_string(emb->shape[i]);
    }
    return fail(a.embeddings + ": shape: expected [N, " + std::to_string(cfg->embed_dim) +
                "] (model.embed_dim of " + config_path + "), got [" + got + "]");
  }
  const int n = static_cast<int>(emb->shape[0]);

  // Guide targets: names and compact token sequences.
  std::vector<std::string> names;
  std::vector<std::vector<int>> targets;
  if (a.classes.empty()) {
    names = vocab->nouns;
    targets = vocab->tokens;
  } else {
    auto list = load_class_list(a.classes);
    if (!list) return fail(list.error().message);
    // --vocab, else the model's own tokenizer (ClassTokenizer: config.json "tokenizer", else
    // open_clip's merges file).
    auto tok = ClassTokenizer::for_model(a.model, a.vocab);
    if (!tok) return fail(tok.error().message);
    auto map = read_compact_map(config_path, cfg->vocab_size);
    if (!map) return fail(map.error().message);
    for (std::size_t i = 0; i < list->names.size(); ++i) {
      const std::string& name = list->names[i];
      const int line_no = list->lines[i];
      auto ids = tok->encode(name);
      if (!ids) return fail(a.classes + ":" + std::to_string(line_no) + ": " + ids.error().message);
      std::vector<int> seq;
      bool ok = true;
      for (int id : *ids) {
        const auto it = map->find(id);
        if (it == map->end()) {
          std::fprintf(stderr,
                       "anomnovic infer decoder: %s:%d: skipping class '%s': token %d ('%s') is "
                       "not in the model vocabulary\n",
                       a.classes.c_str(), line_no, name.c_str(), id, tok->token_string(id).c_str());
          ok = false;
          break;
        }
        seq.push_back(it->second);
      }
      if (!ok) continue;
      seq.push_back(0);
      if (seq.size() < 2 || static_cast<int>(seq.size()) > cfg->token_length) {
        std::fprintf(stderr,
                     "anomnovic infer decoder: %s:%d: skipping class '%s': %zu tokens, the model "
                     "allows 1..%d\n",
                     a.classes.c_str(), line_no, name.c_str(), seq.size() - 1,
                     cfg->token_length - 1);
        continue;
      }
      names.push_back(name);
      targets.push_back(std::move(seq));
    }
    if (targets.empty()) return fail(a.classes + ": no usable class names");
  }
  auto trie = runtime::TokenTrie::build(targets, cfg->vocab_size, cfg->token_length);
  if (!trie) return fail(trie.error().message);

  runtime::NovicDecoderOptions opt;
  opt.isa = rt->isa;
  opt.placement = rt->placement;
  opt.max_crops = std::max(1, std::min(n, 8));
  opt.max_beams = gen.k;
  auto dec = runtime::NovicDecoder::load(a.model, *rt->pool, opt);
  if (!dec) return fail(dec.error().message);
  runtime::NovicBeams out = (*dec)->make_output();

  nlohmann::ordered_json j = nlohmann::ordered_json::array();
  if (!a.json) std::printf("%-6s %-5s %-32s %-14s %s\n", "index", "rank", "noun", "prob", "score");
  for (int i0 = 0; i0 < n; i0 += opt.max_crops) {
    const int m = std::min(opt.max_crops, n - i0);
    const float* e = emb->data.data() + static_cast<std::size_t>(i0) * cfg->embed_dim;
    if (!(*dec)->generate(e, m, gen, &*trie, &out)) return fail("generation failed");
    for (int i = 0; i < m; ++i) {
      nlohmann::ordered_json results = nlohmann::ordered_json::array();
      int rank = 0;
      for (int b = 0; b < out.k; ++b) {
        const std::size_t ib = static_cast<std::size_t>(i * out.k + b);
        const float score = out.scores[ib];
        const int target = out.targets[ib];
        if (!std::isfinite(score) || target < 0) continue;
        const std::string& noun = names[static_cast<std::size_t>(target)];
        std::vector<int> tokens;
        const int* s = out.seq(i, b);
        for (int c = 0; c < out.lengths[ib] && s[c] != 0; ++c) tokens.push_back(s[c]);
        ++rank;
        if (a.json) {
          results.push_back({{"noun", noun},
                             {"prob", static_cast<double>(out.probs[ib])},
                             {"score", static_cast<double>(score)},
                             {"tokens", tokens}});
        } else {
          std::printf("%-6d %-5d %-32s %-14.6e %.6f\n", i0 + i, rank, noun.c_str(),
                      static_cast<double>(out.probs[ib]), static_cast<double>(score));
        }
      }
      if (a.json) j.push_back({{"index", i0 + i}, {"results", std::move(results)}});
    }
  }
  if (a.json) std::printf("%s\n", j.dump().c_str());
  return 0;
}

}  // namespace

void add_infer_decoder_command(CLI::App* infer, int* exit_code) {
  auto args = std::make_shared<InferDecoderArgs>();
  CLI::App* cmd = infer->add_subcommand(
      "decoder", "NOVIC token decoder: CLIP embeddings [N, F] .npy -> top nouns per embedding");
  cmd->add_option("--model", args->model, "Model directory (config.json + model.safetensors)")
      ->required();
  cmd->add_option("--embeddings", args->embeddings, "CLIP embeddings, float32 [N, F] .npy")
      ->required();
  cmd->add_option("--classes", args->classes,
                  "Prompted mode: class names, one per line (default: the model's noun list)");
  cmd->add_option("--vocab", args->vocab,
                  "CLIP BPE merges file for --classes (default: the model's tokenizer, "
                  "config.json \"tokenizer\", else DIR/bpe_simple_vocab_16e6.txt.gz)");
  cmd->add_option("--mode", args->mode, "p (default), r or greedy");
  cmd->add_option("--beam", args->beam, "Beam width K (default 10; greedy uses 1)");
  cmd->add_flag("--json", args->json, "Print the results as JSON on stdout");
  add_runtime_options(cmd, &args->rt);
  cmd->callback([args, exit_code] { *exit_code = infer_decoder(*args); });
}

}  // namespace anomnovic::component
