// classifier.cpp: see classifier.hpp.
#include "anomnovic/component/classifier.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <unordered_map>

#include "anomnovic/runtime/bpe_tokenizer.hpp"
#include "anomnovic/runtime/spm_tokenizer.hpp"

namespace anomnovic::component {

using runtime::Status;

namespace {

std::string trim(const std::string& s) {
  const auto b = s.find_first_not_of(" \t\r\n");
  if (b == std::string::npos) return {};
  const auto e = s.find_last_not_of(" \t\r\n");
  return s.substr(b, e - b + 1);
}

}  // namespace

runtime::Expected<std::unordered_map<int, int>> read_compact_map(const std::string& path,
                                                                 int vocab_size) {
  std::ifstream in(path);
  if (!in) return runtime::make_error(Status::kIoError, path + ": cannot open");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const std::exception& e) {
    return runtime::make_error(Status::kParseError, path + ": invalid JSON: " + e.what());
  }
  const auto tc = j.find("target_config");
  if (tc == j.end() || !tc->is_object() || !tc->contains("compact_unmap") ||
      !(*tc)["compact_unmap"].is_array()) {
    return runtime::make_error(
        Status::kNotFound,
        path + ": target_config.compact_unmap (array) is required for a class list");
  }
  const auto& unmap = (*tc)["compact_unmap"];
  if (static_cast<int>(unmap.size()) != vocab_size) {
    return runtime::make_error(Status::kShapeMismatch,
                               path + ": target_config.compact_unmap: expected " +
                                   std::to_string(vocab_size) + " entries (vocab_size), got " +
                                   std::to_string(unmap.size()));
  }
  std::unordered_map<int, int> map;
  for (int c = 1; c < vocab_size; ++c) {
    const auto& v = unmap[static_cast<std::size_t>(c)];
    if (!v.is_number_integer()) {
      return runtime::make_error(
          Status::kParseError,
          path + ": target_config.compact_unmap[" + std::to_string(c) + "]: expected an integer");
    }
    map.emplace(v.get<int>(), c);
  }
  return map;
}

runtime::Expected<ClassTokenizer> ClassTokenizer::for_model(const std::string& dir,
                                                            const std::string& bpe_override) {
  ClassTokenizer t;
  auto load_bpe = [&](const std::string& path,
                      int num_merges) -> runtime::Expected<ClassTokenizer> {
    auto bpe = runtime::BpeTokenizer::load(path, num_merges);
    if (!bpe) return runtime::make_error(bpe.error().code, bpe.error().message);
    t.bpe_ = std::make_shared<const runtime::BpeTokenizer>(std::move(*bpe));
    t.description_ = "CLIP BPE " + path;
    return std::move(t);
  };
  if (!bpe_override.empty()) {
    return load_bpe(bpe_override, runtime::BpeTokenizer::kOpenClipNumMerges);
  }
  const std::string config_path = dir + "/config.json";
  std::ifstream in(config_path);
  const nlohmann::json j = nlohmann::json::parse(in, nullptr, false);
  if (!j.is_object() || !j.contains("tokenizer")) {
    return load_bpe(dir + "/bpe_simple_vocab_16e6.txt.gz",
                    runtime::BpeTokenizer::kOpenClipNumMerges);
  }
  const nlohmann::json& tj = j["tokenizer"];
  if (!tj.is_object() || !tj.contains("file") || !tj["file"].is_string()) {
    return runtime::make_error(Status::kParseError,
                               config_path +
                                   ": tokenizer: expected an object with a \"file\" "
                                   "string");
  }
  const std::string file = dir + "/" + tj["file"].get<std::string>();
  const std::string type = tj.value("type", std::string("bpe"));
  if (type == "sentencepiece") {
    const std::string clean = tj.value("clean", std::string("canonicalize"));
    if (clean != "canonicalize") {
      return runtime::make_error(Status::kUnsupported,
                                 config_path + ": tokenizer.clean: '" + clean +
                                     "' is not supported (expected 'canonicalize')");
    }
    auto spm = runtime::SpmTokenizer::load(file);
    if (!spm) return runtime::make_error(spm.error().code, spm.error().message);
    t.spm_ = std::make_shared<const runtime::SpmTokenizer>(std::move(*spm));
    t.description_ = "SentencePiece " + file;
    return t;
  }
  if (type != "bpe") {
    return runtime::make_error(Status::kUnsupported,
                               config_path + ": tokenizer.type: '" + type +
                                   "' is not supported (expected 'bpe' or 'sentencepiece')");
  }
  if (!tj.contains("num_merges") || !tj["num_merges"].is_number_integer()) {
    return runtime::make_error(Status::kParseError,
                               config_path + ": tokenizer.num_merges: expected an integer");
  }
  return load_bpe(file, tj["num_merges"].get<int>());
}

runtime::Expected<std::vector<int>> ClassTokenizer::encode(const std::string& name) const {
  if (spm_) return spm_->encode(name);
  return bpe_->encode(name);
}

std::string ClassTokenizer::token_string(int id) const {
  return spm_ ? spm_->token_string(id) : bpe_->token_string(id);
}

namespace {

std::string class_where(const ClassList& list, std::size_t i) {
  if (i < list.lines.size()) return list.source + ":" + std::to_string(list.lines[i]);
  return list.source + ": class " + std::to_string(i + 1);
}

// Copies s into a kNounBytes buffer, cut at a UTF-8 character boundary.
void copy_noun(const std::string& s, char* dst) noexcept {
  std::size_t n = std::min(s.size(), static_cast<std::size_t>(kNounBytes - 1));
  if (n < s.size()) {
    while (n > 0 && (static_cast<unsigned char>(s[n]) & 0xC0u) == 0x80u) --n;
  }
  std::memcpy(dst, s.data(), n);
  dst[n] = '\0';
}

// The guide target a beam's tokens reach: the leaf of a finished beam, or (a beam still live
// after the last step, returned without its end token) the leaf below the node it stopped at.
int beam_target(const runtime::TokenTrie& trie, const int* seq, int len, int target) noexcept {
  if (target >= 0) return target;
  int node = 0;
  for (int c = 0; c < len; ++c) {
    if (seq[c] == 0) break;
    node = trie.child(node, seq[c]);
    if (node < 0) return -1;
  }
  const int leaf = trie.child(node, 0);
  return leaf < 0 ? -1 : trie.target(leaf);
}

}  // namespace

bool parse_classifier_mode(const std::string& s, ClassifierMode* out) noexcept {
  if (s == "p") {
    *out = ClassifierMode::kPlain;
  } else if (s == "r") {
    *out = ClassifierMode::kRenorm;
  } else if (s == "greedy") {
    *out = ClassifierMode::kGreedy;
  } else {
    return false;
  }
  return true;
}

runtime::Expected<ClassList> load_class_list(const std::string& path) {
  std::ifstream in(path);
  if (!in) return runtime::make_error(Status::kIoError, path + ": cannot open class list");
  ClassList list;
  list.source = path;
  std::string line;
  int line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    std::string name = trim(line);
    if (name.empty()) continue;
    list.names.push_back(std::move(name));
    list.lines.push_back(line_no);
  }
  if (in.bad()) return runtime::make_error(Status::kIoError, path + ": read error");
  return list;
}

runtime::Expected<std::unique_ptr<Classifier>> Classifier::configure(
    const std::string& dir, const ClassifierOptions& options) {
  const std::string tag = "classifier " + dir + ": ";
  auto bad = [&](const std::string& m) {
    return runtime::make_error(Status::kInvalidArgument, tag + m);
  };
  if (options.pool == nullptr) return bad("options.pool: a worker pool is required");
  if (options.max_crops < 1) {
    return bad("max_crops: expected >= 1, got " + std::to_string(options.max_crops));
  }
  if (options.beam < 1) return bad("beam: expected >= 1, got " + std::to_string(options.beam));
  const int k = options.mode == ClassifierMode::kGreedy ? 1 : options.beam;
  if (options.top_k < 1 || options.top_k > std::min(kMaxTopNouns, k)) {
    return bad("top_k: expected 1.." + std::to_string(std::min(kMaxTopNouns, k)) +
               " (<= beam and <= " + std::to_string(kMaxTopNouns) + "), got " +
               std::to_string(options.top_k));
  }
  if (!(options.temperature > 0.0f) || !std::isfinite(options.temperature)) {
    return bad("temperature: expected a finite value > 0, got " +
               std::to_string(options.temperature));
  }
  if (options.max_frame_width < 1 || options.max_frame_height < 1) {
    return bad("max frame size: expected >= 1 x 1, got " + std::to_string(options.max_frame_width) +
               " x " + std::to_string(options.max_frame_height));
  }
  namespace fs = std::filesystem;
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) {
    return runtime::make_error(Status::kNotFound, tag + "not a directory");
  }
  const std::string tower_dir = dir + "/tower";
  if (!fs::is_directory(tower_dir, ec)) {
    return runtime::make_error(
        Status::kNotFound,
        tag + tower_dir +
            ": missing image tower directory (a classifier model directory is the decoder "
            "directory plus tower/ with config.json + visual.safetensors; see docs/novic.md)");
  }

  std::unique_ptr<Classifier> c(new Classifier());
  c->options_ = options;

  const std::string config_path = dir + "/config.json";
  runtime::NovicDecoderOptions dopt;
  dopt.isa = options.isa;
  dopt.placement = options.placement;
  dopt.max_crops = options.max_crops;
  dopt.max_beams = k;
  auto dec = runtime::NovicDecoder::load(dir, *options.pool, dopt);
  if (!dec) return runtime::make_error(dec.error().code, tag + dec.error().message);
  c->decoder_ = std::move(*dec);
  const runtime::NovicDecoderConfig& dc = c->decoder_->config();

  runtime::ClipTowerOptions topt;
  topt.isa = options.isa;
  topt.placement = options.placement;
  topt.max_batch = options.max_crops;
  auto tower = runtime::ClipTower::load(tower_dir, *options.pool, topt);
  if (!tower) return runtime::make_error(tower.error().code, tag + tower.error().message);
  c->tower_ = std::move(*tower);
  const runtime::ClipTowerConfig& tc = c->tower_->config();
  if (tc.embed_dim != dc.embed_dim) {
    return runtime::make_error(
        Status::kShapeMismatch,
        tag + "embed_dim of " + tower_dir + "/config.json (" + std::to_string(tc.embed_dim) +
            ") differs from model.embed_dim of " + config_path + " (" +
            std::to_string(dc.embed_dim) + "): the tower does not belong to this decoder");
  }

  // Guide targets.
  std::vector<std::vector<int>> targets;
  if (!options.classes) {
    auto vocab = runtime::parse_novic_vocab(config_path, dc);
    if (!vocab) return runtime::make_error(vocab.error().code, tag + vocab.error().message);
    if (vocab->nouns.empty()) {
      return runtime::make_error(Status::kNotFound, tag + config_path + ": vocab.nouns is empty");
    }
    c->names_ = std::move(vocab->nouns);
    targets = std::move(vocab->tokens);
  } else {
    const ClassList& list = *options.classes;
    c->prompted_ = true;
    if (list.names.empty()) {
      return runtime::make_error(Status::kInvalidArgument,
                                 tag + list.source + ": the class list is empty");
    }
    auto tok = ClassTokenizer::for_model(dir, options.vocab_path);
    if (!tok) {
      return runtime::make_error(tok.error().code,
                                 tag + "tokenizer for the class list: " + tok.error().message);
    }
    auto map = read_compact_map(config_path, dc.vocab_size);
    if (!map) return runtime::make_error(map.error().code, tag + map.error().message);
    std::unordered_map<std::string, std::size_t> seen;
    for (std::size_t i = 0; i < list.names.size(); ++i) {
      const std::string& name = list.names[i];
      if (trim(name).empty()) {
        return runtime::make_error(Status::kInvalidArgument,
                                   tag + class_where(list, i) + ": empty class name");
      }
      const auto [it, fresh] = seen.emplace(name, i);
      if (!fresh) {
        return runtime::make_error(Status::kInvalidArgument,
                                   tag + class_where(list, i) + ": duplicate class '" + name +
                                       "' (first at " + class_where(list, it->second) + ")");
      }
      auto ids = tok->encode(name);
      if (!ids) {
        return runtime::make_error(ids.error().code,
                                   tag + class_where(list, i) + ": " + ids.error().message);
      }
      std::vector<int> seq;
      for (int id : *ids) {
        const auto m = map->find(id);
        if (m == map->end()) {
          return runtime::make_error(Status::kNotFound,
                                     tag + class_where(list, i) + ": class '" + name + "': token " +
                                         std::to_string(id) + " ('" + tok->token_string(id) +
                                         "') is not in the model vocabulary (target_config."
                                         "compact_unmap of " +
                                         config_path + ")");
        }
        seq.push_back(m->second);
      }
      seq.push_back(0);
      if (seq.size() < 2 || static_cast<int>(seq.size()) > dc.token_length) {
        return runtime::make_error(Status::kOutOfRange,
                                   tag + class_where(list, i) + ": class '" + name +
                                       "': " + std::to_string(seq.size() - 1) +
                                       " tokens, the model allows 1.." +
                                       std::to_string(dc.token_length - 1) + " (token_length - 1)");
      }
      targets.push_back(std::move(seq));
    }
    // Two different names with the same token sequence (e.g. differing only in case) would be
    // one trie leaf: the later one could never be returned.
    std::unordered_map<std::string, std::size_t> seqs;
    for (std::size_t i = 0; i < targets.size(); ++i) {
      std::string key(reinterpret_cast<const char*>(targets[i].data()),
                      targets[i].size() * sizeof(int));
      const auto [it, fresh] = seqs.emplace(std::move(key), i);
      if (!fresh) {
        return runtime::make_error(Status::kInvalidArgument,
                                   tag + class_where(list, i) + ": class '" + list.names[i] +
                                       "' tokenizes like '" + list.names[it->second] + "' (" +
                                       class_where(list, it->second) + "): duplicate class");
      }
    }
    c->names_ = list.names;
  }
  auto trie = runtime::TokenTrie::build(targets, dc.vocab_size, dc.token_length);
  if (!trie) return runtime::make_error(trie.error().code, tag + "guide: " + trie.error().message);
  c->trie_.emplace(std::move(*trie));

  CropConfig cc = options.crop;
  cc.mean = tc.input_mean;
  cc.std = tc.input_std;
  cc.max_frame_width = options.max_frame_width;
  cc.max_frame_height = options.max_frame_height;
  auto cropper = Cropper::configure(cc, options.max_crops, tc.image_size);
  if (!cropper) return runtime::make_error(cropper.error().code, tag + cropper.error().message);
  c->cropper_.emplace(std::move(*cropper));

  c->gen_.k = k;
  c->gen_.temperature = options.temperature;
  c->gen_.guide = options.mode == ClassifierMode::kRenorm ? runtime::GuideMode::kRenorm
                                                          : runtime::GuideMode::kPlain;
  c->beams_ = c->decoder_->make_output();
  c->rgb_.resize(static_cast<std::size_t>(options.max_frame_width) * options.max_frame_height * 3);
  return c;
}

int Classifier::classify(const ImageView& frame, const Box* boxes, int count, CropClass* out,
                         ClassifyTimes* times) noexcept {
  using clock = std::chrono::steady_clock;
  auto ms = [](clock::time_point a, clock::time_point b) {
    return std::chrono::duration<float, std::milli>(b - a).count();
  };
  if (count < 0 || frame.data == nullptr || frame.width < 1 || frame.height < 1 ||
      frame.width > options_.max_frame_width || frame.height > options_.max_frame_height) {
    return -1;
  }
  const int cn = channels(frame.format);
  const std::size_t row_bytes = static_cast<std::size_t>(frame.width) * cn;
  if (frame.step < row_bytes) return -1;
  const int n = std::min(count, options_.max_crops);
  if (times != nullptr) *times = ClassifyTimes{};
  if (n == 0) return 0;

  const auto t0 = clock::now();
  const std::uint8_t* rgb = frame.data;
  if (frame.format != PixelFormat::kRgb8 || frame.step != row_bytes) {
    std::uint8_t* dst = rgb_.data();
    for (int y = 0; y < frame.height; ++y) {
      const std::uint8_t* src = frame.data + frame.step * static_cast<std::size_t>(y);
      std::uint8_t* d = dst + static_cast<std::size_t>(y) * frame.width * 3;
      switch (frame.format) {
        case PixelFormat::kRgb8:
          std::memcpy(d, src, row_bytes);
          break;
        case PixelFormat::kBgr8:
          for (int x = 0; x < frame.width; ++x) {
            d[3 * x] = src[3 * x + 2];
            d[3 * x + 1] = src[3 * x + 1];
            d[3 * x + 2] = src[3 * x];
          }
          break;
        case PixelFormat::kMono8:
          for (int x = 0; x < frame.width; ++x) d[3 * x] = d[3 * x + 1] = d[3 * x + 2] = src[x];
          break;
      }
    }
    rgb = dst;
  }
  if (cropper_->run(rgb, frame.width, frame.height, boxes, n, tower_->input()) != n) return -1;
  const auto t1 = clock::now();
  tower_->run(n);
  const auto t2 = clock::now();
  if (!decoder_->generate(tower_->output(), n, gen_, &*trie_, &beams_)) return -1;
  const auto t3 = clock::now();

  const int top_k = options_.top_k;
  for (int i = 0; i < n; ++i) {
    CropClass& r = out[i];
    r.count = 0;
    for (int b = 0; b < beams_.k && r.count < top_k; ++b) {
      const std::size_t ib = static_cast<std::size_t>(i * beams_.k + b);
      const float score = beams_.scores[ib];
      if (!std::isfinite(score)) continue;
      const int target =
          beam_target(*trie_, beams_.seq(i, b), beams_.lengths[ib], beams_.targets[ib]);
      if (target < 0 || target >= static_cast<int>(names_.size())) continue;
      NounResult& nr = r.top[static_cast<std::size_t>(r.count++)];
      nr.index = target;
      nr.score = score;
      nr.prob = beams_.probs[ib];
      copy_noun(names_[static_cast<std::size_t>(target)], nr.noun);
    }
    for (int j = r.count; j < kMaxTopNouns; ++j) {
      NounResult& nr = r.top[static_cast<std::size_t>(j)];
      nr.index = -1;
      nr.score = -std::numeric_limits<float>::infinity();
      nr.prob = 0.0f;
      nr.noun[0] = '\0';
    }
  }
  if (times != nullptr) {
    times->crops_ms = ms(t0, t1);
    times->tower_ms = ms(t1, t2);
    times->decoder_ms = ms(t2, t3);
  }
  return n;
}

}  // namespace anomnovic::component
