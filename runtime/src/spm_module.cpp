// spm_module.cpp: libanomnovic_spm, the only code that links Debian's libsentencepiece. A plain C
// interface that runtime/src/spm_tokenizer.cpp loads with dlopen(RTLD_LOCAL | RTLD_DEEPBIND).
//
// Why a separate module: libsentencepiece.so carries its own copy of protobuf-lite with exported
// symbols. Linked into a process that also loads libprotobuf.so (libtorch does: anomnovic-train,
// anomnovic-bench, the libtorch reference tests), the two copies interpose each other and the
// process crashes in libprotobuf's static initialisers before main. Loaded locally and
// deep-bound, libsentencepiece resolves protobuf to its own copy and its symbols never reach the
// global scope. Nothing here throws across the C boundary.
#include <sentencepiece_processor.h>

#include <algorithm>
#include <cstring>
#include <new>
#include <string>
#include <vector>

namespace {

void copy_out(const std::string& s, char* out, int cap) {
  if (out == nullptr || cap <= 0) return;
  const std::size_t n = std::min(s.size(), static_cast<std::size_t>(cap - 1));
  std::memcpy(out, s.data(), n);
  out[n] = '\0';
}

}  // namespace

extern "C" {

// A processor for the model file, or null with a message in err.
__attribute__((visibility("default"))) void* anomnovic_spm_load(const char* path, char* err,
                                                                int err_cap) {
  try {
    auto* sp = new sentencepiece::SentencePieceProcessor();
    const auto st = sp->Load(path);
    if (!st.ok()) {
      copy_out(st.ToString(), err, err_cap);
      delete sp;
      return nullptr;
    }
    return sp;
  } catch (const std::exception& e) {
    copy_out(e.what(), err, err_cap);
    return nullptr;
  }
}

__attribute__((visibility("default"))) void anomnovic_spm_free(void* h) {
  delete static_cast<sentencepiece::SentencePieceProcessor*>(h);
}

// Ids of text into ids[0 .. cap): returns their count (which may exceed cap: call again with a
// larger buffer), or -1 with a message in err.
__attribute__((visibility("default"))) int anomnovic_spm_encode(void* h, const char* text, int* ids,
                                                                int cap, char* err, int err_cap) {
  try {
    std::vector<int> v;
    const auto st = static_cast<sentencepiece::SentencePieceProcessor*>(h)->Encode(text, &v);
    if (!st.ok()) {
      copy_out(st.ToString(), err, err_cap);
      return -1;
    }
    std::copy_n(v.begin(), std::min<std::size_t>(v.size(), cap > 0 ? cap : 0), ids);
    return static_cast<int>(v.size());
  } catch (const std::exception& e) {
    copy_out(e.what(), err, err_cap);
    return -1;
  }
}

// The piece of an id into out (NUL-terminated, cut at cap); returns its full length.
__attribute__((visibility("default"))) int anomnovic_spm_piece(void* h, int id, char* out,
                                                               int cap) {
  try {
    const std::string p = static_cast<sentencepiece::SentencePieceProcessor*>(h)->IdToPiece(id);
    copy_out(p, out, cap);
    return static_cast<int>(p.size());
  } catch (const std::exception&) {
    copy_out("", out, cap);
    return 0;
  }
}

// 0: piece count, 1: eos id.
__attribute__((visibility("default"))) int anomnovic_spm_info(void* h, int what) {
  const auto* sp = static_cast<sentencepiece::SentencePieceProcessor*>(h);
  switch (what) {
    case 0:
      return sp->GetPieceSize();
    case 1:
      return sp->eos_id();
    default:
      return -1;
  }
}

}  // extern "C"
