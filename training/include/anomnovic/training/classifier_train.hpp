// classifier_train.hpp: the demo NOVIC classifier trained here (`anomnovic-train classifier`,
// docs/training.md "Classifier"): a small open_clip ViT tower (training/torch_clip) and the NOVIC
// decoder (training/torch_novic) trained end to end with teacher-forced cross-entropy on the
// compact token sequences of the object names, from augmented crops of the named RGBA cut-outs
// of data/objects (object_pool.hpp). Output: a full classifier directory (decoder files + tower/)
// that component::Classifier and `anomnovic infer classifier` load.
//
// Tokenizer: a byte-level BPE merges file learned from the guide noun list (learn_bpe_merges),
// in the CLIP merges format that runtime::BpeTokenizer reads (header line, then "a b" lines),
// so the token ids are the runtime tokenizer's; only the ids that nouns use become compact ids.
//
// Held-out split (split_heldout): every object name with several images keeps its last image
// (objects.json order) out of training; those images are the evaluation set of unseen images.
// Names with one image are all trained on (their evaluation is on unseen augmentations only).
#pragma once

#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"
#include "anomnovic/training/object_pool.hpp"

namespace anomnovic::training {

// Learns up to num_merges BPE merges from the words of `texts` (lower-cased ASCII; pieces split
// as the CLIP pre-tokenizer does for ASCII: letter runs, single digits, runs of other non-space
// characters; "</w>" on a piece's last symbol). Each step merges the most frequent adjacent pair
// (count >= 2; ties: the lexicographically smallest pair). Returns the merge lines "a b".
// Error: a text with a non-ASCII or control character (named).
runtime::Expected<std::vector<std::string>> learn_bpe_merges(const std::vector<std::string>& texts,
                                                             int num_merges);

// Writes the merges file: "#version: 0.2 ..." header + one merge per line.
runtime::Result write_bpe_merges(const std::vector<std::string>& merges, const std::string& path);

// The guide vocabulary: nouns with their compact token sequences (ending with 0), the compact
// -> tokenizer id map (entry 0 = the tokenizer's end-of-text id) and token_length = Cmax = the
// longest sequence + 1 (NOVIC's generation runs Cmax - 1 steps, so a target needs < Cmax tokens).
struct NounVocab {
  std::vector<std::string> nouns;
  std::vector<std::vector<int>> tokens;
  std::vector<int> compact_unmap;
  int token_length = 0;  // Cmax
  int dropped = 0;       // guide nouns longer than max_tokens (skipped)
};
// Tokenizes `nouns` (deduplicated after BpeTokenizer::clean, first spelling kept) with the
// merges file, keeping guide nouns of <= max_tokens BPE tokens; `required` (the object names,
// listed first) are always kept, whatever their length.
runtime::Expected<NounVocab> build_noun_vocab(const std::vector<std::string>& nouns,
                                              const std::vector<std::string>& required,
                                              const std::string& merges_path, int num_merges,
                                              int max_tokens);

// Train / held-out split described above (indices into sprites).
struct HeldoutSplit {
  std::vector<int> train, heldout;
};
HeldoutSplit split_heldout(const std::vector<Sprite>& sprites);

struct CropAugment {
  int size = 64;
  double scale_min = 0.55, scale_max = 1.0;  // object long side / crop side
  double p_rotate = 0.5, max_rotate_deg = 25.0;
  double aspect = 1.15;  // h/w stretch within [1/x, x]
  double brightness = 0.3, contrast = 0.3, saturation = 0.4, hue = 0.04;
};
// One size x size RGB (CV_8UC3) crop: a random background (solid colour, two-colour gradient or
// smoothed noise texture), the cut-out (crop_to_alpha'd RGBA) pasted with random scale, stretch,
// rotation and offset, then colour jitter of the whole crop.
cv::Mat make_object_crop(const cv::Mat& rgba, const CropAugment& a, std::mt19937_64& rng);

struct ClassifierTrainConfig {
  std::string data_dir = "data";
  std::string out_dir;
  std::string nouns_file;  // guide nouns, one per line ("" = the object names only)
  int image_size = 64, patch_size = 8, width = 160, layers = 4, head_width = 32;
  int embed_dim = 128;
  int dec_hidden = 128, dec_heads = 4, dec_layers = 2, dec_feedfwd = 256, prefix_len = 2;
  int bpe_merges = 3000, max_tokens = 8;
  int epochs = 30;
  int samples_per_epoch = 4096;  // augmented crops per epoch
  int batch = 64;
  double lr = 1e-3, min_lr = 1e-5, weight_decay = 0.05;
  int warmup_epochs = 1;
  std::uint64_t seed = 1;
  int threads = 2;
  long max_steps = 0;         // stop after this many steps in this run (smoke tests)
  double time_limit_min = 0;  // stop at an epoch end after this many minutes
  bool resume = false;
};

// Trains or resumes (out_dir/checkpoint). Per epoch: checkpoint/ (weights.pt, optimizer.pt,
// state.json), the classifier directory out_dir/model/ (config.json, model.safetensors,
// nouns.txt, bpe_merges.txt, heldout.json, tower/) and a line of out_dir/train_log.jsonl.
runtime::Result train_classifier(const ClassifierTrainConfig& cfg);

struct ClassifierEvalConfig {
  std::string model_dir, data_dir = "data", out_json;
  int beam = 10;
  int augment_per_image = 2;  // seen objects: unseen augmentations per training image
  std::uint64_t seed = 12345;
  int threads = 1;
};
// Top-1 / top-5 of the runtime Classifier (prompt-free, mode p, beam) on (a) the held-out images
// listed in model_dir/heldout.json, (b) fresh augmentations of the training images; writes JSON.
runtime::Result eval_classifier(const ClassifierEvalConfig& cfg);

}  // namespace anomnovic::training
