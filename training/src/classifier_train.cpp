// classifier_train.cpp: see classifier_train.hpp.
#include "anomnovic/training/classifier_train.hpp"

#include <torch/torch.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <numeric>
#include <opencv2/imgproc.hpp>
#include <set>

#include "anomnovic/component/classifier.hpp"
#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/runtime/bpe_tokenizer.hpp"
#include "anomnovic/runtime/worker_pool.hpp"
#include "anomnovic/training/augment.hpp"
#include "anomnovic/training/checkpoint.hpp"
#include "anomnovic/training/progress.hpp"
#include "anomnovic/training/torch_clip.hpp"
#include "anomnovic/training/torch_novic.hpp"

namespace anomnovic::training {

namespace fs = std::filesystem;
using runtime::Expected;
using runtime::make_error;
using runtime::Result;
using runtime::Status;

namespace {

// ASCII pieces of one lower-cased text: letter runs, single digits, other non-space runs.
std::vector<std::string> ascii_pieces(const std::string& t) {
  std::vector<std::string> out;
  std::size_t i = 0;
  auto alpha = [](char c) { return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z'); };
  auto digit = [](char c) { return c >= '0' && c <= '9'; };
  while (i < t.size()) {
    const char c = t[i];
    if (c == ' ') {
      ++i;
      continue;
    }
    std::size_t j = i + 1;
    if (alpha(c)) {
      while (j < t.size() && alpha(t[j])) ++j;
    } else if (!digit(c)) {
      while (j < t.size() && t[j] != ' ' && !alpha(t[j]) && !digit(t[j])) ++j;
    }
    out.push_back(t.substr(i, j - i));
    i = j;
  }
  return out;
}

}  // namespace

Expected<std::vector<std::string>> learn_bpe_merges(const std::vector<std::string>& texts,
                                                    int num_merges) {
  std::map<std::string, long> word_count;
  for (const std::string& raw : texts) {
    for (unsigned char ch : raw) {
      if (ch < 0x20 || ch > 0x7e) {
        return make_error(Status::kInvalidArgument,
                          "learn_bpe_merges: '" + raw +
                              "' has a non-ASCII or control character (only printable ASCII "
                              "nouns are supported)");
      }
    }
    for (const std::string& p : ascii_pieces(runtime::BpeTokenizer::clean(raw))) ++word_count[p];
  }
  // Each word as a symbol list; the last symbol carries "</w>".
  std::vector<std::vector<std::string>> words;
  std::vector<long> counts;
  for (const auto& [w, n] : word_count) {
    std::vector<std::string> s;
    for (char ch : w) s.emplace_back(1, ch);
    s.back() += "</w>";
    words.push_back(std::move(s));
    counts.push_back(n);
  }
  std::vector<std::string> merges;
  while (static_cast<int>(merges.size()) < num_merges) {
    std::map<std::pair<std::string, std::string>, long> pairs;
    for (std::size_t i = 0; i < words.size(); ++i) {
      for (std::size_t k = 0; k + 1 < words[i].size(); ++k) {
        pairs[{words[i][k], words[i][k + 1]}] += counts[i];
      }
    }
    const std::pair<std::string, std::string>* best = nullptr;
    long best_n = 1;
    for (const auto& [p, n] : pairs) {  // map order: the smallest pair wins ties
      if (n > best_n) best = &p, best_n = n;
    }
    if (best == nullptr) break;
    const auto [a, b] = *best;
    merges.push_back(a + " " + b);
    for (auto& w : words) {
      std::vector<std::string> m;
      for (std::size_t k = 0; k < w.size(); ++k) {
        if (k + 1 < w.size() && w[k] == a && w[k + 1] == b) {
          m.push_back(a + b);
          ++k;
        } else {
          m.push_back(w[k]);
        }
      }
      w = std::move(m);
    }
  }
  return merges;
}

Result write_bpe_merges(const std::vector<std::string>& merges, const std::string& path) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f << "#version: 0.2 - learned by anomnovic-train classifier (" << merges.size() << " merges)\n";
  for (const auto& m : merges) f << m << "\n";
  f.close();
  if (!f) return make_error(Status::kIoError, path + ": cannot write");
  return {};
}

Expected<NounVocab> build_noun_vocab(const std::vector<std::string>& nouns,
                                     const std::vector<std::string>& required,
                                     const std::string& merges_path, int num_merges,
                                     int max_tokens) {
  auto tok = runtime::BpeTokenizer::load(merges_path, num_merges);
  if (!tok) return tok.error();
  NounVocab v;
  std::set<std::string> seen, need;
  std::map<int, int> used;  // tokenizer id -> compact id (assigned after)
  std::vector<std::vector<int>> ids;
  for (const auto& r : required) need.insert(runtime::BpeTokenizer::clean(r));
  std::vector<std::string> all = required;
  all.insert(all.end(), nouns.begin(), nouns.end());
  for (const std::string& n : all) {
    const std::string key = runtime::BpeTokenizer::clean(n);
    if (key.empty() || !seen.insert(key).second) continue;
    std::vector<int> t = tok->encode(n);
    if (static_cast<int>(t.size()) > max_tokens && need.count(key) == 0) {
      ++v.dropped;
      continue;
    }
    for (int id : t) used[id] = 0;
    v.nouns.push_back(n);
    ids.push_back(std::move(t));
  }
  v.compact_unmap.push_back(tok->eot_id());
  for (auto& [id, c] : used) {
    c = static_cast<int>(v.compact_unmap.size());
    v.compact_unmap.push_back(id);
  }
  for (const auto& t : ids) {
    std::vector<int> c;
    for (int id : t) c.push_back(used.at(id));
    c.push_back(0);
    // NOVIC generation runs at most Cmax - 1 steps, so a target of exactly Cmax tokens (incl.
    // its end) never finishes: Cmax is one more than the longest target.
    v.token_length = std::max(v.token_length, static_cast<int>(c.size()) + 1);
    v.tokens.push_back(std::move(c));
  }
  return v;
}

HeldoutSplit split_heldout(const std::vector<Sprite>& sprites) {
  std::map<std::string, std::vector<int>> by_name;
  for (int i = 0; i < static_cast<int>(sprites.size()); ++i) by_name[sprites[i].name].push_back(i);
  std::set<int> held;
  for (const auto& [name, idx] : by_name) {
    if (idx.size() >= 2) held.insert(idx.back());
  }
  HeldoutSplit s;
  for (int i = 0; i < static_cast<int>(sprites.size()); ++i) {
    (held.count(i) != 0 ? s.heldout : s.train).push_back(i);
  }
  return s;
}

cv::Mat make_object_crop(const cv::Mat& rgba, const CropAugment& a, std::mt19937_64& rng) {
  const int S = a.size;
  cv::Mat bg(S, S, CV_8UC3);
  auto colour = [&] {
    return cv::Scalar(uniform(rng, 0, 255), uniform(rng, 0, 255), uniform(rng, 0, 255));
  };
  const double kind = uniform(rng, 0, 1);
  if (kind < 0.35) {
    bg.setTo(colour());
  } else if (kind < 0.65) {  // two-colour linear gradient in a random direction
    const cv::Scalar c0 = colour(), c1 = colour();
    const double ang = uniform(rng, 0, 2 * M_PI), dx = std::cos(ang), dy = std::sin(ang);
    for (int y = 0; y < S; ++y) {
      auto* p = bg.ptr<cv::Vec3b>(y);
      for (int x = 0; x < S; ++x) {
        const double t = std::clamp(0.5 + ((x - S / 2.0) * dx + (y - S / 2.0) * dy) / S, 0.0, 1.0);
        for (int c = 0; c < 3; ++c) p[x][c] = cv::saturate_cast<uchar>(c0[c] * (1 - t) + c1[c] * t);
      }
    }
  } else {  // smoothed noise texture around a base colour
    const int g = 2 + static_cast<int>(uniform(rng, 0, 10));
    cv::Mat small(g, g, CV_8UC3);
    const cv::Scalar base = colour();
    const double amp = uniform(rng, 20, 110);
    for (int y = 0; y < g; ++y) {
      for (int x = 0; x < g; ++x) {
        for (int c = 0; c < 3; ++c) {
          small.at<cv::Vec3b>(y, x)[c] =
              cv::saturate_cast<uchar>(base[c] + uniform(rng, -amp, amp));
        }
      }
    }
    cv::resize(small, bg, cv::Size(S, S), 0, 0, cv::INTER_CUBIC);
    cv::Mat fine(S, S, CV_8UC3);
    cv::randn(fine, cv::Scalar::all(0), cv::Scalar::all(uniform(rng, 0, 15)));
    bg += fine;
  }
  const cv::Mat obj = crop_to_alpha(rgba);
  const double side = uniform(rng, a.scale_min, a.scale_max) * S;
  const double stretch = std::exp(uniform(rng, -std::log(a.aspect), std::log(a.aspect)));
  double w = obj.cols, h = obj.rows * stretch;
  const double k = side / std::max(w, h);
  w *= k, h *= k;
  const double angle =
      uniform(rng, 0, 1) < a.p_rotate ? uniform(rng, -a.max_rotate_deg, a.max_rotate_deg) : 0.0;
  const double mx = std::max(0.0, (S - w) / 2), my = std::max(0.0, (S - h) / 2);
  const cv::Point2f centre(static_cast<float>(S / 2.0 + uniform(rng, -mx, mx) * 0.8),
                           static_cast<float>(S / 2.0 + uniform(rng, -my, my) * 0.8));
  cv::Mat mask(S, S, CV_8UC1, cv::Scalar(0));
  const cv::Mat clip(S, S, CV_8UC1, cv::Scalar(255));
  paste_sprite(bg, mask, clip, obj, centre,
               cv::Size2f(static_cast<float>(w), static_cast<float>(h)), angle);
  cv::Mat f;
  bg.convertTo(f, CV_32FC3);
  jitter_colour(f, uniform(rng, 1 - a.brightness, 1 + a.brightness),
                uniform(rng, 1 - a.contrast, 1 + a.contrast),
                uniform(rng, 1 - a.saturation, 1 + a.saturation), uniform(rng, -a.hue, a.hue));
  f.convertTo(bg, CV_8UC3);
  return bg;
}

namespace {

runtime::ClipTowerConfig tower_config(const ClassifierTrainConfig& c) {
  runtime::ClipTowerConfig t;
  t.arch = runtime::ClipTowerArch::kOpenClip;
  t.image_size = c.image_size;
  t.patch_size = c.patch_size;
  t.width = c.width;
  t.layers = c.layers;
  t.head_width = c.head_width;
  t.mlp_ratio = 4.0;
  t.embed_dim = c.embed_dim;
  t.quick_gelu = false;
  return t;
}

nlohmann::json model_json(const ClassifierTrainConfig& c) {
  return {
      {"image_size", c.image_size},   {"patch_size", c.patch_size}, {"width", c.width},
      {"layers", c.layers},           {"head_width", c.head_width}, {"embed_dim", c.embed_dim},
      {"dec_hidden", c.dec_hidden},   {"dec_heads", c.dec_heads},   {"dec_layers", c.dec_layers},
      {"dec_feedfwd", c.dec_feedfwd}, {"prefix_len", c.prefix_len}, {"bpe_merges", c.bpe_merges},
      {"max_tokens", c.max_tokens}};
}

std::string validate(const ClassifierTrainConfig& c) {
  auto bad = [](const std::string& f, long v, const std::string& e) {
    return "classifier: " + f + " = " + std::to_string(v) + ", expected " + e;
  };
  if (c.image_size < 8 || c.patch_size < 1 || c.image_size % c.patch_size != 0) {
    return bad("image_size", c.image_size, "a multiple of --patch-size, >= 8");
  }
  if (c.head_width != 32 && c.head_width != 64 && c.head_width != 80) {
    return bad("head_width", c.head_width, "32, 64 or 80 (the runtime's attention kernels)");
  }
  if (c.width % c.head_width != 0) return bad("width", c.width, "a multiple of head_width");
  if (c.layers < 1) return bad("layers", c.layers, ">= 1");
  if (c.dec_heads < 1 || c.dec_hidden % c.dec_heads != 0) {
    return bad("dec_hidden", c.dec_hidden, "a multiple of --dec-heads");
  }
  if (c.dec_layers < 1 || c.dec_feedfwd < 1 || c.prefix_len < 1 || c.embed_dim < 1) {
    return bad("dec_layers/dec_feedfwd/prefix_len/embed_dim", 0, ">= 1");
  }
  if (c.batch < 1 || c.epochs < 1 || c.samples_per_epoch < c.batch) {
    return bad("batch/epochs/samples_per_epoch", c.batch, ">= 1 and samples >= batch");
  }
  if (c.max_tokens < 1 || c.bpe_merges < 0) return bad("max_tokens", c.max_tokens, ">= 1");
  return {};
}

Expected<std::vector<std::string>> read_lines(const std::string& path) {
  std::ifstream in(path);
  if (!in) return make_error(Status::kNotFound, path + ": cannot read the noun list");
  std::vector<std::string> out;
  std::string line;
  while (std::getline(in, line)) {
    const auto b = line.find_first_not_of(" \t\r"), e = line.find_last_not_of(" \t\r");
    if (b == std::string::npos || line[b] == '#') continue;
    out.push_back(line.substr(b, e - b + 1));
  }
  return out;
}

// All trainable tensors in a fixed order: tower then decoder.
struct Params {
  TowerWeights tower;
  NovicWeights dec;
  std::vector<torch::Tensor> list() const {
    std::vector<torch::Tensor> v;
    for (const auto& [k, t] : tower) v.push_back(t);
    for (const auto& [k, t] : dec) v.push_back(t);
    return v;
  }
};

torch::Tensor to_input(const std::vector<cv::Mat>& crops, const runtime::ClipTowerConfig& t) {
  const int64_t b = static_cast<int64_t>(crops.size()), s = t.image_size, plane = s * s;
  torch::Tensor x = torch::empty({b, 3, s, s});
  float* p = x.data_ptr<float>();
  for (int64_t i = 0; i < b; ++i) {
    for (int y = 0; y < s; ++y) {
      const auto* row = crops[static_cast<std::size_t>(i)].ptr<cv::Vec3b>(y);
      for (int xx = 0; xx < s; ++xx) {
        for (int c = 0; c < 3; ++c) {
          p[(i * 3 + c) * plane + y * s + xx] =
              (row[xx][c] / 255.0f - t.input_mean[c]) / t.input_std[c];
        }
      }
    }
  }
  return x;
}

Result save_checkpoint(const Params& p, torch::optim::Optimizer& opt, const nlohmann::json& state,
                       const std::string& out_dir) {
  return write_checkpoint_dir(out_dir, state, [&](const fs::path& dir) {
    torch::serialize::OutputArchive wa;
    for (const auto& [k, t] : p.tower) wa.write(k, t.detach());
    for (const auto& [k, t] : p.dec) wa.write(k, t.detach());
    wa.save_to((dir / "weights.pt").string());
    torch::serialize::OutputArchive oa;
    opt.save(oa);
    oa.save_to((dir / "optimizer.pt").string());
  });
}

Expected<nlohmann::json> load_checkpoint(Params& p, torch::optim::Optimizer& opt,
                                         const ClassifierTrainConfig& cfg) {
  auto j = read_checkpoint_state(cfg.out_dir, {{"model", model_json(cfg)},
                                               {"seed", cfg.seed},
                                               {"batch", cfg.batch},
                                               {"samples_per_epoch", cfg.samples_per_epoch}});
  if (!j) return j.error();
  const fs::path dir = fs::path(cfg.out_dir) / "checkpoint";
  try {
    torch::NoGradGuard ng;
    torch::serialize::InputArchive wa;
    wa.load_from((dir / "weights.pt").string());
    auto read = [&](auto& map) {
      for (auto& [k, t] : map) {
        torch::Tensor v;
        wa.read(k, v);
        TORCH_CHECK(v.sizes() == t.sizes(), "tensor ", k, " has shape ", v.sizes(), ", expected ",
                    t.sizes());
        t.copy_(v);
      }
    };
    read(p.tower);
    read(p.dec);
    torch::serialize::InputArchive oa;
    oa.load_from((dir / "optimizer.pt").string());
    opt.load(oa);
  } catch (const std::exception& e) {
    return make_error(Status::kParseError, dir.string() + ": cannot load checkpoint: " + e.what());
  }
  return j;
}

Result export_classifier(const ClassifierTrainConfig& cfg, const Params& p,
                         const runtime::NovicDecoderConfig& dc, const NounVocab& v,
                         const std::string& merges_file, int num_merges,
                         const std::vector<Sprite>& sprites, const HeldoutSplit& split,
                         const nlohmann::json& provenance) {
  const fs::path dir = fs::path(cfg.out_dir) / "model";
  runtime::NovicVocab nv{v.nouns, v.tokens};
  nlohmann::json extra = {{"tokenizer",
                           {{"file", "bpe_merges.txt"},
                            {"num_merges", num_merges},
                            {"note", "CLIP BPE format, merges learned from the noun list"}}},
                          {"source", provenance},
                          {"files", {{"tower", "tower"}}}};
  if (auto r = export_novic_decoder(dc, p.dec, nv, v.compact_unmap, extra, dir.string()); !r) {
    return r;
  }
  if (auto r = export_tower(tower_config(cfg), p.tower, (dir / "tower").string()); !r) return r;
  std::error_code ec;
  fs::copy_file(merges_file, dir / "bpe_merges.txt", fs::copy_options::overwrite_existing, ec);
  if (ec)
    return make_error(Status::kIoError, (dir / "bpe_merges.txt").string() + ": " + ec.message());
  std::ofstream nf((dir / "nouns.txt").string(), std::ios::trunc);
  for (const auto& n : v.nouns) nf << n << "\n";
  nlohmann::json h = nlohmann::json::array();
  for (int i : split.heldout) {
    h.push_back({{"id", sprites[i].id}, {"name", sprites[i].name}});
  }
  std::ofstream((dir / "heldout.json").string(), std::ios::trunc)
      << nlohmann::json({{"heldout", h}, {"train_images", split.train.size()}}).dump(1) << "\n";
  return {};
}

}  // namespace

Result train_classifier(const ClassifierTrainConfig& cfg) {
  if (auto m = validate(cfg); !m.empty()) return make_error(Status::kInvalidArgument, m);
  torch::set_num_threads(cfg.threads);
  auto pool = load_object_pool(cfg.data_dir, "");
  if (!pool) return pool.error();
  const std::vector<Sprite>& sprites = pool.value();
  const HeldoutSplit split = split_heldout(sprites);
  std::vector<std::string> names;
  for (const auto& s : sprites) names.push_back(s.name);
  std::vector<std::string> guide;
  if (!cfg.nouns_file.empty()) {
    auto g = read_lines(cfg.nouns_file);
    if (!g) return g.error();
    guide = std::move(g.value());
  }
  std::error_code ec;
  fs::create_directories(cfg.out_dir, ec);
  if (ec) return make_error(Status::kIoError, cfg.out_dir + ": " + ec.message());
  // Tokenizer: merges learned from the object names and the guide list (deterministic).
  std::vector<std::string> all = names;
  all.insert(all.end(), guide.begin(), guide.end());
  auto merges = learn_bpe_merges(all, cfg.bpe_merges);
  if (!merges) return merges.error();
  const std::string merges_file = (fs::path(cfg.out_dir) / "bpe_merges.txt").string();
  if (auto r = write_bpe_merges(merges.value(), merges_file); !r) return r;
  const int num_merges = static_cast<int>(merges.value().size());
  auto vocab = build_noun_vocab(guide, names, merges_file, num_merges, cfg.max_tokens);
  if (!vocab) return vocab.error();
  const NounVocab& v = vocab.value();
  std::map<std::string, int> noun_index;
  for (int i = 0; i < static_cast<int>(v.nouns.size()); ++i) {
    noun_index.emplace(runtime::BpeTokenizer::clean(v.nouns[i]), i);
  }
  std::vector<int> target_of(sprites.size());
  for (std::size_t i = 0; i < sprites.size(); ++i) {
    target_of[i] = noun_index.at(runtime::BpeTokenizer::clean(sprites[i].name));
  }
  runtime::NovicDecoderConfig dc;
  dc.embed_dim = cfg.embed_dim;
  dc.hidden_dim = cfg.dec_hidden;
  dc.num_heads = cfg.dec_heads;
  dc.num_layers = cfg.dec_layers;
  dc.feedfwd_dim = cfg.dec_feedfwd;
  dc.prefix_len = cfg.prefix_len;
  dc.vocab_size = static_cast<int>(v.compact_unmap.size());
  dc.token_length = v.token_length;
  const runtime::ClipTowerConfig tc = tower_config(cfg);
  std::fprintf(stderr,
               "%zu images (%zu train, %zu held out), %zu object names; guide %zu nouns (%d "
               "dropped, > %d tokens); %d merges, V %d, Cmax %d\n",
               sprites.size(), split.train.size(), split.heldout.size(),
               std::set<std::string>(names.begin(), names.end()).size(), v.nouns.size(), v.dropped,
               cfg.max_tokens, num_merges, dc.vocab_size, dc.token_length);

  Params p;
  p.tower = random_tower_weights(tc, mix(cfg.seed, 1));
  p.dec = random_novic_weights(dc, mix(cfg.seed, 2));
  {  // LayerNorm weights start at 1 for training (random_tower_weights jitters them for goldens)
    torch::NoGradGuard ng;
    for (auto& [k, t] : p.tower) {
      const bool norm = k.find("ln_") != std::string::npos;
      if (norm && k.size() > 7 && k.compare(k.size() - 7, 7, ".weight") == 0) t.fill_(1.0);
      if (norm && k.size() > 5 && k.compare(k.size() - 5, 5, ".bias") == 0) t.zero_();
      if (k.find("attn.in_proj_bias") != std::string::npos ||
          k.find("out_proj.bias") != std::string::npos ||
          k.find("c_fc.bias") != std::string::npos || k.find("c_proj.bias") != std::string::npos) {
        t.zero_();
      }
    }
  }
  std::vector<torch::Tensor> decay, no_decay;
  for (auto* m : {&p.tower, &p.dec}) {
    for (auto& [k, t] : *m) {
      t.set_requires_grad(true);
      (t.dim() <= 1 || k.find("bias") != std::string::npos ||
               k.find("embedding") != std::string::npos
           ? no_decay
           : decay)
          .push_back(t);
    }
  }
  std::vector<torch::optim::OptimizerParamGroup> groups;
  groups.emplace_back(decay,
                      std::make_unique<torch::optim::AdamWOptions>(
                          torch::optim::AdamWOptions(cfg.lr).weight_decay(cfg.weight_decay)));
  groups.emplace_back(no_decay, std::make_unique<torch::optim::AdamWOptions>(
                                    torch::optim::AdamWOptions(cfg.lr).weight_decay(0.0)));
  torch::optim::AdamW opt(std::move(groups));

  int epochs_done = 0;
  long steps = 0;
  double train_seconds = 0;
  if (cfg.resume) {
    auto st = load_checkpoint(p, opt, cfg);
    if (!st) return st.error();
    epochs_done = st.value().value("epochs_done", 0);
    steps = st.value().value("steps", 0L);
    train_seconds = st.value().value("train_seconds", 0.0);
    std::fprintf(stderr, "resumed from %s/checkpoint: %d epochs done, %ld steps\n",
                 cfg.out_dir.c_str(), epochs_done, steps);
  }
  std::size_t params = 0;
  for (const auto& t : p.list()) params += static_cast<std::size_t>(t.numel());
  const nlohmann::json provenance = {{"trained_by", "anomnovic-train classifier"},
                                     {"seed", cfg.seed},
                                     {"parameters", params},
                                     {"object_names", names.size()},
                                     {"guide_nouns_file", fs::path(cfg.nouns_file).filename()}};
  const int steps_per_epoch = cfg.samples_per_epoch / cfg.batch;
  const long total_steps = static_cast<long>(steps_per_epoch) * cfg.epochs;
  const long warm = static_cast<long>(steps_per_epoch) * cfg.warmup_epochs;
  auto lr_at = [&](long s) {
    if (s < warm) return cfg.lr * (s + 1) / warm;
    const double t = static_cast<double>(s - warm) / std::max(1L, total_steps - warm);
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1 + std::cos(M_PI * std::min(1.0, t)));
  };
  std::fprintf(stderr, "%zu parameters, %d steps per epoch of %d crops\n", params, steps_per_epoch,
               cfg.batch);
  if (epochs_done >= cfg.epochs) {
    std::fprintf(stderr, "already trained %d of %d epochs\n", epochs_done, cfg.epochs);
    return export_classifier(cfg, p, dc, v, merges_file, num_merges, sprites, split, provenance);
  }
  CropAugment aug;
  aug.size = cfg.image_size;
  const bool tty = isatty(fileno(stderr));
  const auto run_start = std::chrono::steady_clock::now();
  long run_steps = 0;
  std::ofstream log((fs::path(cfg.out_dir) / "train_log.jsonl").string(), std::ios::app);
  for (int epoch = epochs_done; epoch < cfg.epochs; ++epoch) {
    const auto epoch_start = std::chrono::steady_clock::now();
    std::mt19937_64 rng(mix(cfg.seed, static_cast<std::uint64_t>(epoch) + 100));
    double loss_sum = 0, acc_sum = 0;
    int n = 0;
    auto last_print = std::chrono::steady_clock::now() - std::chrono::seconds(100);
    for (int step = 0; step < steps_per_epoch; ++step) {
      std::vector<cv::Mat> crops;
      std::vector<int> tgt;
      for (int b = 0; b < cfg.batch; ++b) {
        const int i =
            split.train[std::uniform_int_distribution<std::size_t>(0, split.train.size() - 1)(rng)];
        crops.push_back(make_object_crop(sprites[i].rgba, aug, rng));
        tgt.push_back(target_of[i]);
      }
      int T = 0;
      for (int t : tgt) T = std::max(T, static_cast<int>(v.tokens[t].size()));
      torch::Tensor labels = torch::full({cfg.batch, T}, -100, torch::kLong);
      torch::Tensor inputs = torch::zeros({cfg.batch, T - 1}, torch::kLong);
      for (int b = 0; b < cfg.batch; ++b) {
        const auto& tk = v.tokens[tgt[b]];
        for (std::size_t c = 0; c < tk.size(); ++c) {
          labels[b][static_cast<int64_t>(c)] = tk[c];
          if (c + 1 < tk.size()) inputs[b][static_cast<int64_t>(c)] = tk[c];
        }
      }
      const double lr = lr_at(steps);
      for (auto& g : opt.param_groups()) {
        static_cast<torch::optim::AdamWOptions&>(g.options()).lr(lr);
      }
      opt.zero_grad();
      const torch::Tensor emb = torch_tower_forward(tc, p.tower, to_input(crops, tc));
      const torch::Tensor logits = torch_novic_logits(dc, p.dec, emb, inputs);
      const torch::Tensor loss = torch::nn::functional::cross_entropy(
          logits.reshape({-1, dc.vocab_size}), labels.reshape({-1}),
          torch::nn::functional::CrossEntropyFuncOptions().ignore_index(-100));
      loss.backward();
      torch::nn::utils::clip_grad_norm_(p.list(), 1.0);
      opt.step();
      {  // sequence accuracy of the teacher-forced argmax (all tokens right)
        torch::NoGradGuard ng;
        const torch::Tensor ok = (logits.argmax(-1) == labels).logical_or(labels == -100);
        acc_sum += ok.all(1).to(torch::kFloat).mean().item<double>();
      }
      ++steps, ++run_steps, ++n;
      loss_sum += loss.item<double>();
      const auto now = std::chrono::steady_clock::now();
      const double run_s = std::chrono::duration<double>(now - run_start).count();
      const double rate = run_steps * cfg.batch / std::max(1e-9, run_s);
      const long left = total_steps - steps;
      if (tty || now - last_print > std::chrono::seconds(15) || step + 1 == steps_per_epoch) {
        last_print = now;
        std::fprintf(stderr,
                     "%s[epoch %d/%d] step %d/%d loss %.4f seq-acc %.3f lr %.2e | %.1f img/s | "
                     "ETA %s%s",
                     tty ? "\r" : "", epoch + 1, cfg.epochs, step + 1, steps_per_epoch,
                     loss_sum / n, acc_sum / n, lr, rate,
                     fmt_duration(left * cfg.batch / std::max(rate, 1e-9)).c_str(),
                     tty ? "   " : "\n");
      }
      if (cfg.max_steps > 0 && run_steps >= cfg.max_steps) break;
    }
    if (tty) std::fputc('\n', stderr);
    const double epoch_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - epoch_start).count();
    train_seconds += epoch_s;
    if (cfg.max_steps > 0 && run_steps >= cfg.max_steps && n != steps_per_epoch) break;
    epochs_done = epoch + 1;
    log << nlohmann::json({{"epoch", epochs_done},
                           {"steps", steps},
                           {"loss", loss_sum / n},
                           {"seq_acc", acc_sum / n},
                           {"lr", lr_at(steps - 1)},
                           {"seconds", epoch_s}})
               .dump()
        << "\n"
        << std::flush;
    const nlohmann::json state = {{"epochs_done", epochs_done},
                                  {"steps", steps},
                                  {"train_seconds", train_seconds},
                                  {"seed", cfg.seed},
                                  {"batch", cfg.batch},
                                  {"epochs", cfg.epochs},
                                  {"samples_per_epoch", cfg.samples_per_epoch},
                                  {"model", model_json(cfg)}};
    if (auto r = save_checkpoint(p, opt, state, cfg.out_dir); !r) return r;
    if (auto r =
            export_classifier(cfg, p, dc, v, merges_file, num_merges, sprites, split, provenance);
        !r) {
      return r;
    }
    const double run_min =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start).count() / 60;
    if (cfg.time_limit_min > 0 && run_min >= cfg.time_limit_min) {
      std::fprintf(stderr, "time limit reached after %d epochs; resume with --resume\n",
                   epochs_done);
      break;
    }
    if (cfg.max_steps > 0 && run_steps >= cfg.max_steps) break;
  }
  return {};
}

Result eval_classifier(const ClassifierEvalConfig& cfg) {
  const fs::path hp = fs::path(cfg.model_dir) / "heldout.json";
  std::ifstream hin(hp.string());
  if (!hin)
    return make_error(Status::kNotFound, hp.string() +
                                             ": cannot read (not a model "
                                             "trained by anomnovic-train "
                                             "classifier?)");
  nlohmann::json hj;
  try {
    hj = nlohmann::json::parse(hin);
  } catch (const std::exception& e) {
    return make_error(Status::kParseError, hp.string() + ": " + e.what());
  }
  std::set<std::string> held_ids;
  for (const auto& e : hj.at("heldout")) held_ids.insert(e.at("id").get<std::string>());
  auto pool_s = load_object_pool(cfg.data_dir, "");
  if (!pool_s) return pool_s.error();
  runtime::WorkerPoolConfig wc;
  wc.threads = cfg.threads;
  auto wp = runtime::WorkerPool::create(wc);
  if (!wp) return wp.error();
  auto tcfg = runtime::parse_clip_tower_config(
      (fs::path(cfg.model_dir) / "tower" / "config.json").string());
  if (!tcfg) return tcfg.error();
  component::ClassifierOptions o;
  o.pool = wp.value().get();
  o.isa = kernels::best_isa();
  o.beam = cfg.beam;
  o.top_k = std::min(5, cfg.beam);
  o.max_crops = 8;
  o.crop.dilation = 1.0f;
  o.crop.square = false;
  o.crop.border = component::CropBorder::kClip;
  o.max_frame_width = o.max_frame_height = tcfg.value().image_size;
  auto clf = component::Classifier::configure(cfg.model_dir, o);
  if (!clf) return clf.error();
  CropAugment aug;
  aug.size = tcfg.value().image_size;
  struct Item {
    int sprite;
    cv::Mat crop;
  };
  std::vector<Item> held, seen;
  std::mt19937_64 rng(cfg.seed);
  const auto& sprites = pool_s.value();
  for (int i = 0; i < static_cast<int>(sprites.size()); ++i) {
    if (held_ids.count(sprites[i].id) != 0) {
      held.push_back({i, make_object_crop(sprites[i].rgba, aug, rng)});
    } else {
      for (int k = 0; k < cfg.augment_per_image; ++k) {
        seen.push_back({i, make_object_crop(sprites[i].rgba, aug, rng)});
      }
    }
  }
  if (held.size() != held_ids.size()) {
    return make_error(Status::kInvalidArgument,
                      hp.string() + ": " + std::to_string(held_ids.size()) +
                          " held-out ids, but only " + std::to_string(held.size()) +
                          " are in the object pool (different data version?)");
  }
  auto run = [&](const std::vector<Item>& items, nlohmann::json* per) {
    int top1 = 0, top5 = 0;
    std::vector<component::CropClass> out(1);
    for (const Item& it : items) {
      const component::ImageView view{it.crop.cols, it.crop.rows, component::PixelFormat::kRgb8,
                                      it.crop.step[0], it.crop.data};
      component::Box whole;
      whole.w = static_cast<float>(it.crop.cols);
      whole.h = static_cast<float>(it.crop.rows);
      (*clf)->classify(view, &whole, 1, out.data());
      const std::string want = runtime::BpeTokenizer::clean(sprites[it.sprite].name);
      int rank = -1;
      nlohmann::json preds = nlohmann::json::array();
      for (int k = 0; k < out[0].count; ++k) {
        preds.push_back(out[0].top[k].noun);
        if (rank < 0 && runtime::BpeTokenizer::clean(out[0].top[k].noun) == want) rank = k;
      }
      top1 += rank == 0;
      top5 += rank >= 0 && rank < 5;
      if (per != nullptr) {
        per->push_back({{"id", sprites[it.sprite].id},
                        {"name", sprites[it.sprite].name},
                        {"rank", rank},
                        {"top5", preds}});
      }
    }
    const double n = std::max<std::size_t>(1, items.size());
    return nlohmann::json{{"images", items.size()}, {"top1", top1 / n}, {"top5", top5 / n}};
  };
  nlohmann::json per_held = nlohmann::json::array();
  nlohmann::json j;
  j["model"] = fs::path(cfg.model_dir).filename().string();
  j["beam"] = cfg.beam;
  j["mode"] = "p";
  j["seed"] = cfg.seed;
  j["guide_nouns"] = (*clf)->target_names().size();
  j["heldout_images"] = run(held, &per_held);
  j["heldout_images"]["note"] =
      "one unseen image per object name with several images, one augmented crop each";
  j["train_images_new_augmentations"] = run(seen, nullptr);
  j["train_images_new_augmentations"]["note"] =
      "the training images under fresh random augmentations / backgrounds (seen objects)";
  j["heldout_predictions"] = per_held;
  std::fprintf(stderr,
               "held-out images: %zu, top-1 %.3f, top-5 %.3f; train images (new "
               "augmentations): %zu, top-1 %.3f, top-5 %.3f\n",
               held.size(), j["heldout_images"]["top1"].get<double>(),
               j["heldout_images"]["top5"].get<double>(), seen.size(),
               j["train_images_new_augmentations"]["top1"].get<double>(),
               j["train_images_new_augmentations"]["top5"].get<double>());
  if (!cfg.out_json.empty()) {
    std::ofstream f(cfg.out_json, std::ios::trunc);
    f << j.dump(1) << "\n";
    if (!f) return make_error(Status::kIoError, cfg.out_json + ": cannot write");
  }
  return {};
}

}  // namespace anomnovic::training
