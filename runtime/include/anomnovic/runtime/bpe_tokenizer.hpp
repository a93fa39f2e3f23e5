// bpe_tokenizer.hpp: the CLIP byte-level BPE tokenizer (open_clip v2.23.0 SimpleTokenizer,
// clean='lower'; the same id table as HF CLIPTokenizerFast for OpenAI-CLIP-derived models).
//
//   Expected<BpeTokenizer> tok = BpeTokenizer::load(model_dir + "/bpe_simple_vocab_16e6.txt.gz");
//   std::vector<int> ids = tok->encode("Cue ball");             // no specials
//   std::vector<int> ids2 = tok->encode_with_specials("cue");   // [sot, ..., eot]
//   Expected<std::string> s = tok->decode_clean(ids2);           // "cue"
//
// Id table (exactly as open_clip builds it): ids 0..255 are the byte-to-unicode alphabet in
// open_clip's order ('!'..'~', U+00A1..U+00AC, U+00AE..U+00FF, then the remaining bytes as
// U+0100..), 256..511 the same strings + "</w>", then the concatenations of the merge lines
// [1, 1 + num_merges) in file order (line 0 is the "#version" header), then
// "<start_of_text>" and "<end_of_text>" (HF names them <|startoftext|> / <|endoftext|>; the ids
// are the same). With the upstream file and num_merges = 48894 that is 49408 ids, sot 49406,
// eot 49407. Where two entries have the same string, the later id wins for encoding (Python dict
// semantics); the merge rank of a repeated pair is its last line (same reason).
//
// Cleaning (clean(), applied by encode()) follows open_clip's _clean_lower:
//   ftfy.fix_text -> html.unescape twice -> strip -> whitespace collapse -> lowercase.
// ftfy is reproduced only in part (the deterministic fixers of ftfy 6.1.1's default config,
// looped to a fixed point as fix_text does): its own HTML unescape (only when the text has no
// '<'; "&name;" for the entity table below and numeric "&#..;"), C1 controls decoded as
// windows-1252, Latin ligatures (U+FB00..FB06, IJ, DŽ, LJ, NJ, ŉ), full-/half-width forms
// (U+FF01..U+FFEF via NFKC, U+3000 -> ' '), curly quotes (U+02BC, U+2018..201B -> ', U+201C..
// 201F -> "), control-char removal (U+0000..0008, 000B, 000E..001F, 007F, 206A..206F, FEFF,
// FFF9..FFFC) and NFC. NOT reproduced: mojibake repair (fix_encoding and its sub-steps),
// terminal-escape removal, and ftfy's upper-cased entity names ("&EACUTE;"). Text that needs
// those gives different ids than open_clip.
// html.unescape follows Python's rules (numeric references with the windows-1252 and
// invalid-code-point tables, the legacy no-semicolon names, longest-prefix matching) over the
// HTML 4.01 entity set (252 names, with HTML5's values for lang/rang) plus &apos; and the
// upper-case legacy names (&AMP; &LT; &GT; &QUOT; &COPY; &REG;): 259 names. The other ~2000
// HTML5-only names are left as text.
// Whitespace is Python's str.isspace set. Lowercasing, NFC, NFKC and the letter/number classes
// of the pre-tokenizer come from ICU (Debian libicu-dev, ICU 72 = Unicode 15.0, the Unicode
// version of the `regex` module open_clip uses): \p{L} = Lu|Ll|Lt|Lm|Lo, \p{N} = Nd|Nl|No,
// lowercase = full Unicode lowercase of the root locale (like Python's str.lower(), including
// final sigma). The IGNORECASE flag of open_clip's pattern only matters for the contractions
// ('S, 'T, ...), which are matched case-insensitively; its effect on character classes (e.g.
// U+0345) is not reproduced. Invalid UTF-8 in the input is read as U+FFFD per maximal subpart.
//
// Pre-tokenizer: at each position, in this order, the first alternative that matches:
//   <start_of_text> | <end_of_text> | 's|'t|'re|'ve|'m|'ll|'d | \p{L}+ | \p{N} | [^\s\p{L}\p{N}]+
// (whitespace between pieces is dropped). A literal "<start_of_text>" in the text becomes the
// sot id, as in open_clip. Each piece: UTF-8 bytes -> byte ids, "</w>" on the last symbol,
// merges by lowest rank (all non-overlapping occurrences left to right), cached per piece.
//
// Thread safety: every const member is safe to call concurrently (the BPE cache has its own
// mutex). Configure-time use only: encode and decode allocate.
#pragma once

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

class BpeTokenizer {
 public:
  // open_clip's slice merges[1 : 49152-256-2+1].
  static constexpr int kOpenClipNumMerges = 49152 - 256 - 2;
  static constexpr const char* kSotString = "<start_of_text>";
  static constexpr const char* kEotString = "<end_of_text>";

  // Reads the merges file: gzip (by magic bytes; a name ending in ".gz" must be gzip) or plain
  // UTF-8 text. Needs at least 1 + num_merges lines; every used line must be two
  // space-separated symbols. Errors name the file (and the line where there is one):
  // missing/unreadable file, corrupt or truncated gzip stream, invalid UTF-8, too few lines,
  // malformed line.
  static Expected<BpeTokenizer> load(const std::string& vocab_path,
                                     int num_merges = kOpenClipNumMerges);

  BpeTokenizer(BpeTokenizer&&) noexcept;
  BpeTokenizer& operator=(BpeTokenizer&&) noexcept;
  ~BpeTokenizer();

  // open_clip _clean_lower as described above (UTF-8 in, UTF-8 out).
  static std::string clean(std::string_view text);
  // open_clip _clean_canonicalize (the clean of its SigLIP tokenizers, e.g. NOVIC's ta4):
  // basic_clean as above (the ftfy subset, html.unescape twice), then canonicalize_text: '_' ->
  // ' ', every ASCII punctuation character (Python's string.punctuation) removed, lowercase,
  // whitespace collapse and strip. Example: "Jack-o'-Lantern_(toy)" -> "jackolantern toy".
  static std::string clean_canonicalize(std::string_view text);

  // SimpleTokenizer.encode: BPE ids of clean(text), no specials, no length limit.
  std::vector<int> encode(std::string_view text) const;
  // [sot] + encode(text) + [eot] (SimpleTokenizer.__call__ before its padding/truncation).
  std::vector<int> encode_with_specials(std::string_view text) const;

  // SimpleTokenizer.decode: concatenates token strings (specials included, as their literal
  // names), maps them back to bytes, decodes UTF-8 with U+FFFD replacement (Python
  // errors="replace"), then replaces every "</w>" by a space (so a trailing space remains).
  // Error: an id outside [0, vocab_size()).
  Expected<std::string> decode(std::span<const int> ids) const;
  // HF skip_special_tokens + NOVIC: drops sot/eot, decodes as above, replaces "</w>" by a
  // space, collapses whitespace runs to one space and strips (' '.join(s.split())).
  Expected<std::string> decode_clean(std::span<const int> ids) const;

  // The BPE string of an id (byte-to-unicode alphabet, "</w>" suffix), e.g. "cafÃ©</w>";
  // an empty string for an id outside [0, vocab_size()).
  const std::string& token_string(int id) const;
  // Encoder lookup of a BPE string; -1 if absent.
  int token_id(std::string_view token) const;
  int vocab_size() const { return static_cast<int>(decoder_.size()); }
  int num_merges() const { return num_merges_; }
  int sot_id() const { return sot_id_; }
  int eot_id() const { return eot_id_; }

 private:
  struct Cache;
  BpeTokenizer();
  void bpe_piece(std::string_view piece_utf8, std::vector<int>& out) const;

  std::vector<std::string> decoder_;                         // id -> BPE string (UTF-8)
  std::unordered_map<std::string, int> encoder_;             // BPE string -> id (last wins)
  std::unordered_map<std::uint64_t, std::uint64_t> merges_;  // (a<<32|b) -> (rank<<32|id)
  int byte_sym_[256] = {};                                   // byte -> id of its char
  int byte_sym_end_[256] = {};                               // byte -> id of its char + "</w>"
  int num_merges_ = 0;
  int sot_id_ = -1;
  int eot_id_ = -1;
  std::unique_ptr<Cache> cache_;
};

}  // namespace anomnovic::runtime
