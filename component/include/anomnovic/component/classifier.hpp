// classifier.hpp: the NOVIC crop classifier stage (AnomNOVIC §3.4, models.md §1-2): boxes of a
// full-resolution frame -> dilated square crops -> image tower (all crops as one batch) -> NOVIC
// decoder beam search (all beams of all crops through each step together) -> a noun per box.
//
//   ClassifierOptions o;
//   o.pool = pool.get();                                  // the caller's workers
//   auto c = Classifier::configure("models/novic-classifier", o);   // loads, sizes everything
//   std::vector<CropClass> out(o.max_crops);
//   int n = (*c)->classify(frame, boxes, n_boxes, out.data());      // no alloc, lock or throw
//
// Model directory (docs/novic.md "Classifier model directory"): the decoder-only directory that
// tools/convert_novic_checkpoint.py writes (config.json, model.safetensors, optional
// bpe_simple_vocab_16e6.txt.gz) plus DIR/tower/, an image tower directory that ClipTower::load
// accepts (config.json + visual.safetensors). The tower's embed_dim must equal the decoder's
// model.embed_dim.
//
// Guide: prompt-free, the model's noun list (config.json vocab.nouns / vocab.compact_tokens);
// prompted (options.classes), the user's class names tokenized with the model's tokenizer
// (ClassTokenizer: CLIP BPE or, for SigLIP models, SentencePiece; options.vocab_path overrides it
// with a BPE merges file) and mapped to compact ids through target_config.compact_unmap. An empty
// list, a duplicate name, or a name with a token the model does not know (or longer than Cmax - 1
// tokens) is a configure error naming the source, line and name.
//
// Per classify(): at most max_crops boxes (the first ones; boxes come sorted by score) are
// classified; the caller runs further chunks if it wants more. Each crop: crop_rect() of the box
// (CropConfig: dilation, square, border) squash-resized with PIL's antialiased bicubic filter (the
// Cropper, the same code as `anomnovic infer tower`) and normalised with the tower's mean / std.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <unordered_map>
#include <vector>

#include "anomnovic/component/crops.hpp"
#include "anomnovic/component/localize.hpp"
#include "anomnovic/component/preprocess.hpp"
#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/runtime/clip_tower.hpp"
#include "anomnovic/runtime/novic_decoder.hpp"
#include "anomnovic/runtime/status.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::runtime {
class BpeTokenizer;
class SpmTokenizer;
}  // namespace anomnovic::runtime

namespace anomnovic::component {

// Bytes of a noun buffer including the terminating NUL; longer nouns are cut at a UTF-8
// character boundary (configure() reports none: it only checks that the guide is usable).
inline constexpr int kNounBytes = 96;
// Most nouns kept per crop (top_k <= this and <= beam).
inline constexpr int kMaxTopNouns = 10;

// AnomNOVIC §3.4 (models.md §1.7): detection score = exp(s_p * sum of the noun's token
// log-probs) * anomaly confidence, s_p = 0.14 (NOVIC prob ^ 0.14).
inline constexpr float kNovicScorePower = 0.14f;
inline float detection_score(float novic_log_prob, float anomaly_score,
                             float s_p = kNovicScorePower) noexcept {
  return std::exp(s_p * novic_log_prob) * anomaly_score;
}

struct NounResult {
  int index = -1;  // guide target: index into the class list (prompted) or the model noun list
  float score = -std::numeric_limits<float>::infinity();  // sum of token log-probs
  float prob = 0.0f;                                      // exp(score)
  char noun[kNounBytes] = {};
};

// One crop's result: top[0..count) sorted by score, best first. count 0: no beam reached a
// guide target (then top[0].noun is empty).
struct CropClass {
  int count = 0;
  std::array<NounResult, kMaxTopNouns> top;
  const NounResult& best() const noexcept { return top[0]; }
};

enum class ClassifierMode : std::uint8_t { kPlain = 0 /* p */, kRenorm = 1 /* r */, kGreedy = 2 };
// "p" / "r" / "greedy" -> mode; false otherwise.
bool parse_classifier_mode(const std::string& s, ClassifierMode* out) noexcept;

// A user's class list. `lines` (optional, same length as names) are the source line numbers used
// in error messages; `source` names the list (a file name).
struct ClassList {
  std::string source = "classes";
  std::vector<std::string> names;
  std::vector<int> lines;
};
// One class name per line, surrounding whitespace trimmed, blank lines skipped. Errors: the file
// cannot be read. (Empty lists and duplicates are reported by Classifier::configure.)
runtime::Expected<ClassList> load_class_list(const std::string& path);

// target_config.compact_unmap of a model's config.json as a CLIP id -> compact id map (entry 0,
// the end token, left out). Errors name the file and field.
runtime::Expected<std::unordered_map<int, int>> read_compact_map(const std::string& config_path,
                                                                 int vocab_size);

// The tokenizer class lists are tokenized with for the model in `dir`, chosen by its
// config.json "tokenizer" object:
//   {"type": "sentencepiece", "file": F}: a SentencePiece model (SigLIP towers, e.g. a converted
//     NOVIC ta4; tools/convert_novic_checkpoint.py --tokenizer-spm writes it), open_clip's
//     canonicalize clean (runtime::SpmTokenizer);
//   {"file": F, "num_merges": N}: a CLIP BPE merges file (anomnovic-train classifier writes it);
//   absent: open_clip's merges file DIR/bpe_simple_vocab_16e6.txt.gz (converted DFN5B models).
// A non-empty `bpe_override` (--vocab) is a CLIP BPE merges file with open_clip's merge count and
// replaces the model's tokenizer. Errors name config.json or the tokenizer file.
class ClassTokenizer {
 public:
  static runtime::Expected<ClassTokenizer> for_model(const std::string& dir,
                                                     const std::string& bpe_override = {});
  // Tokenizer ids of a class name (no start or end token).
  runtime::Expected<std::vector<int>> encode(const std::string& name) const;
  // The token's string for messages ("mug</w>", "\u2581mug").
  std::string token_string(int id) const;
  // "CLIP BPE FILE" or "SentencePiece FILE".
  const std::string& description() const { return description_; }

 private:
  std::shared_ptr<const runtime::BpeTokenizer> bpe_;
  std::shared_ptr<const runtime::SpmTokenizer> spm_;
  std::string description_;
};

struct ClassifierOptions {
  int max_crops = 8;  // crops per classify() = the tower's and the decoder's batch
  int beam = 10;      // K (greedy uses 1)
  ClassifierMode mode = ClassifierMode::kPlain;
  float temperature = 1.0f;
  int top_k = 1;                     // nouns kept per crop, 1..min(kMaxTopNouns, beam)
  std::optional<ClassList> classes;  // set: prompted mode
  std::string vocab_path;            // BPE merges for classes; empty: the model's (ClassTokenizer)
  CropConfig crop;                   // dilation / square / border; mean and std come from the tower
  int max_frame_width = 1920;        // largest frame classify() accepts
  int max_frame_height = 1440;
  kernels::Isa isa = kernels::Isa::kScalar;
  runtime::Placement placement = runtime::Placement::kDynamic;
  runtime::WorkerPool* pool = nullptr;  // required; must outlive the classifier
};

struct ClassifyTimes {
  float crops_ms = 0.0f;    // frame conversion (if not packed rgb8) + crops + resize + normalise
  float tower_ms = 0.0f;    // the tower over all crops as one batch
  float decoder_ms = 0.0f;  // beam search over all crops together
};

class Classifier {
 public:
  // Loads DIR/config.json + DIR/model.safetensors (decoder) and DIR/tower (ClipTower::load),
  // builds the guide trie and sizes every buffer. Errors name the file / field / class.
  static runtime::Expected<std::unique_ptr<Classifier>> configure(const std::string& dir,
                                                                  const ClassifierOptions& options);

  // Classifies boxes[0 .. min(count, max_crops)) of `frame` (rgb8 / bgr8 / mono8, any step;
  // boxes in frame pixels) into out[0 .. n) and returns n; -1 (nothing written) for a frame that
  // is empty, above the configured maximum, or whose step is below width * channels, or count
  // < 0. No heap allocation, lock or throw.
  int classify(const ImageView& frame, const Box* boxes, int count, CropClass* out,
               ClassifyTimes* times = nullptr) noexcept;

  int max_crops() const noexcept { return options_.max_crops; }
  bool prompted() const noexcept { return prompted_; }
  // Guide target names: the class list (prompted) or the model noun list.
  const std::vector<std::string>& target_names() const noexcept { return names_; }
  const runtime::ClipTowerConfig& tower_config() const noexcept { return tower_->config(); }
  const runtime::NovicDecoderConfig& decoder_config() const noexcept { return decoder_->config(); }
  const ClassifierOptions& options() const noexcept { return options_; }
  // The tower input of the last classify() ([n][3][S][S], normalised), for tests.
  const float* tower_input() const noexcept { return tower_->input(); }
  // The guide trie the decoder searches (for baselines that run the same search).
  const runtime::TokenTrie& guide_trie() const noexcept { return *trie_; }

 private:
  Classifier() = default;

  ClassifierOptions options_;
  bool prompted_ = false;
  std::vector<std::string> names_;
  std::unique_ptr<runtime::ClipTower> tower_;
  std::unique_ptr<runtime::NovicDecoder> decoder_;
  std::optional<runtime::TokenTrie> trie_;
  std::optional<Cropper> cropper_;
  runtime::GenerationConfig gen_;
  runtime::NovicBeams beams_;
  std::vector<std::uint8_t> rgb_;  // packed rgb8 copy of a frame that is not packed rgb8
};

}  // namespace anomnovic::component
