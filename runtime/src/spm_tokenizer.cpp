// spm_tokenizer.cpp: see spm_tokenizer.hpp. The SentencePiece calls go through the C interface
// of libanomnovic_spm.so (spm_module.cpp), loaded once with dlopen.
#include "anomnovic/runtime/spm_tokenizer.hpp"

#include <dlfcn.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <mutex>

#include "anomnovic/runtime/bpe_tokenizer.hpp"

#ifndef ANOMNOVIC_SPM_MODULE_RELPATH
#define ANOMNOVIC_SPM_MODULE_RELPATH "lib/anomnovic/libanomnovic_spm.so"
#endif

namespace anomnovic::runtime {

namespace {

struct Module {
  void* (*load)(const char*, char*, int) = nullptr;
  void (*free)(void*) = nullptr;
  int (*encode)(void*, const char*, int*, int, char*, int) = nullptr;
  int (*piece)(void*, int, char*, int) = nullptr;
  int (*info)(void*, int) = nullptr;
  std::string error;  // why it could not be loaded
};

template <typename F>
bool bind(void* lib, const char* name, F& f) {
  f = reinterpret_cast<F>(dlsym(lib, name));
  return f != nullptr;
}

Module open_module() {
  Module m;
  std::vector<std::string> tried;
  if (const char* env = std::getenv("ANOMNOVIC_SPM_MODULE"); env != nullptr && *env != '\0') {
    tried.emplace_back(env);
  } else {
    std::error_code ec;
    const std::filesystem::path exe = std::filesystem::read_symlink("/proc/self/exe", ec);
    if (!ec) {
      const std::filesystem::path bin = exe.parent_path();
      tried.push_back((bin / ".." / ANOMNOVIC_SPM_MODULE_RELPATH).lexically_normal().string());
      tried.push_back((bin / "libanomnovic_spm.so").string());
    }
  }
  // RTLD_DEEPBIND keeps libsentencepiece on its own protobuf copy (spm_module.cpp); sanitizer
  // runtimes refuse it, and their builds never load libprotobuf next to it.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
  constexpr int kFlags = RTLD_NOW | RTLD_LOCAL;
#else
  constexpr int kFlags = RTLD_NOW | RTLD_LOCAL | RTLD_DEEPBIND;
#endif
  std::string why;
  for (const std::string& path : tried) {
    void* lib = dlopen(path.c_str(), kFlags);
    if (lib == nullptr) {
      const char* e = dlerror();
      why += "\n  " + path + ": " + (e != nullptr ? e : "dlopen failed");
      continue;
    }
    if (bind(lib, "anomnovic_spm_load", m.load) && bind(lib, "anomnovic_spm_free", m.free) &&
        bind(lib, "anomnovic_spm_encode", m.encode) && bind(lib, "anomnovic_spm_piece", m.piece) &&
        bind(lib, "anomnovic_spm_info", m.info)) {
      return m;
    }
    why += "\n  " + path + ": not the anomnovic SentencePiece module (missing symbols)";
    dlclose(lib);
    m = Module{};
  }
  m.error =
      "the SentencePiece module libanomnovic_spm.so could not be loaded (set "
      "ANOMNOVIC_SPM_MODULE to its path); tried:" +
      (why.empty() ? std::string("\n  (no path: /proc/self/exe unreadable)") : why);
  return m;
}

const Module& module() {
  static const Module kModule = open_module();
  return kModule;
}

}  // namespace

struct SpmTokenizer::Handle {
  void* sp = nullptr;
  ~Handle() {
    if (sp != nullptr) module().free(sp);
  }
};

SpmTokenizer::SpmTokenizer() : h_(std::make_unique<Handle>()) {}
SpmTokenizer::SpmTokenizer(SpmTokenizer&&) noexcept = default;
SpmTokenizer& SpmTokenizer::operator=(SpmTokenizer&&) noexcept = default;
SpmTokenizer::~SpmTokenizer() = default;

Expected<SpmTokenizer> SpmTokenizer::load(const std::string& model_path) {
  if (!std::ifstream(model_path, std::ios::binary)) {
    return make_error(Status::kIoError, model_path + ": cannot open SentencePiece model file");
  }
  const Module& m = module();
  if (m.load == nullptr) {
    return make_error(Status::kUnsupported, model_path + ": " + m.error);
  }
  SpmTokenizer tok;
  tok.path_ = model_path;
  char err[512] = {};
  tok.h_->sp = m.load(model_path.c_str(), err, sizeof(err));
  if (tok.h_->sp == nullptr) {
    return make_error(Status::kParseError,
                      model_path + ": not a SentencePiece model file (" + err + ")");
  }
  if (tok.vocab_size() < 2 || tok.eos_id() < 0) {
    return make_error(Status::kParseError,
                      model_path +
                          ": SentencePiece model without an end-of-sequence piece "
                          "(eos_id " +
                          std::to_string(tok.eos_id()) + ", " + std::to_string(tok.vocab_size()) +
                          " pieces)");
  }
  return tok;
}

Expected<std::vector<int>> SpmTokenizer::encode(std::string_view text) const {
  const std::string clean = BpeTokenizer::clean_canonicalize(text);
  std::vector<int> ids(clean.size() + 8);
  char err[512] = {};
  for (;;) {
    const int n = module().encode(h_->sp, clean.c_str(), ids.data(), static_cast<int>(ids.size()),
                                  err, sizeof(err));
    if (n < 0) {
      return make_error(Status::kInvalidArgument,
                        path_ + ": cannot encode '" + std::string(text) + "': " + err);
    }
    if (static_cast<std::size_t>(n) <= ids.size()) {
      ids.resize(static_cast<std::size_t>(n));
      return ids;
    }
    ids.resize(static_cast<std::size_t>(n));
  }
}

std::string SpmTokenizer::token_string(int id) const {
  if (id < 0 || id >= vocab_size()) return {};
  std::string out(64, '\0');
  const int n = module().piece(h_->sp, id, out.data(), static_cast<int>(out.size()));
  if (n >= static_cast<int>(out.size())) {
    out.assign(static_cast<std::size_t>(n) + 1, '\0');
    module().piece(h_->sp, id, out.data(), static_cast<int>(out.size()));
  }
  out.resize(static_cast<std::size_t>(std::min<int>(n, static_cast<int>(out.size()) - 1)));
  return out;
}

int SpmTokenizer::vocab_size() const { return module().info(h_->sp, 0); }
int SpmTokenizer::eos_id() const { return module().info(h_->sp, 1); }

}  // namespace anomnovic::runtime
