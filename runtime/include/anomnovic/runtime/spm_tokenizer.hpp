// spm_tokenizer.hpp: the SentencePiece tokenizer of open_clip's SigLIP models (NOVIC's ta4:
// HF timm/ViT-B-16-SigLIP, 32000 ids, open_clip HFTokenizer with clean="canonicalize"), for
// tokenizing class lists (prompted mode) of such models.
//
//   Expected<SpmTokenizer> tok = SpmTokenizer::load(model_dir + "/spiece.model");
//   Expected<std::vector<int>> ids = tok->encode("Coffee Mug");  // clean, then pieces; no eos
//
// encode() = BpeTokenizer::clean_canonicalize (open_clip _clean_canonicalize), then
// SentencePieceProcessor::Encode of the cleaned text with the model file's own normalizer
// (Debian libsentencepiece, the library the model was made with). NOVIC's target sequence of a
// name is encode(name) + [eos]; the HF fast tokenizer gives the same ids for canonical text
// (lowercase, single spaces, no punctuation), which is all encode() passes on.
//
// libsentencepiece is not linked into the runtime: it is wrapped by the module
// libanomnovic_spm.so (runtime/src/spm_module.cpp, which says why), loaded on the first load()
// from $ANOMNOVIC_SPM_MODULE if set, else from the executable's directory + "/../"
// ANOMNOVIC_SPM_MODULE_RELPATH (lib/anomnovic/ next to bin/, in the build tree and installed),
// else the executable's own directory. A missing module is a load() error naming the paths tried.
//
// Configure-time use only: load and encode allocate. Every const member is safe to call
// concurrently (SentencePieceProcessor::Encode is const).
#pragma once

#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

class SpmTokenizer {
 public:
  // Reads a SentencePiece model file (ModelProto). Errors name the file: missing, unreadable,
  // not a SentencePiece model, no end-of-sequence piece.
  static Expected<SpmTokenizer> load(const std::string& model_path);

  SpmTokenizer(SpmTokenizer&&) noexcept;
  SpmTokenizer& operator=(SpmTokenizer&&) noexcept;
  ~SpmTokenizer();

  // Ids of the cleaned text, no eos. Error: SentencePiece refuses the text (named).
  Expected<std::vector<int>> encode(std::string_view text) const;
  // The piece of an id ("\u2581mug"); empty for an id outside [0, vocab_size()).
  std::string token_string(int id) const;
  int vocab_size() const;
  int eos_id() const;

 private:
  struct Handle;
  SpmTokenizer();
  std::unique_ptr<Handle> h_;
  std::string path_;
};

}  // namespace anomnovic::runtime
