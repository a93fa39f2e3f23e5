// coco_eval.cpp: pycocotools COCOeval (bbox) in C++; see coco_eval.hpp for the contract.
#include "anomnovic/component/coco_eval.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <numeric>
#include <set>
#include <sstream>
#include <unordered_set>

namespace anomnovic::component {

using nlohmann::json;
using runtime::Expected;
using runtime::Result;
using runtime::Status;

namespace {

std::string type_name(const json& v) {
  if (v.is_number_integer()) return "integer " + v.dump();
  if (v.is_number()) return "number " + v.dump();
  if (v.is_string()) return "string " + v.dump();
  if (v.is_boolean()) return std::string("boolean ") + (v.get<bool>() ? "true" : "false");
  if (v.is_null()) return "null";
  if (v.is_array()) return "an array of " + std::to_string(v.size());
  return "an object";
}

// Field reader: the first error wins; getters return a fallback after an error.
class Fields {
 public:
  explicit Fields(std::string source) : source_(std::move(source)) {}
  bool ok() const { return ok_; }
  const runtime::Error& error() const { return error_; }

  void fail(const std::string& path, const std::string& msg, Status code = Status::kParseError) {
    if (!ok_) return;
    ok_ = false;
    error_ = runtime::make_error(code, source_ + ": " + path + ": " + msg);
  }
  const json* member(const json& obj, const std::string& path, const char* key, bool required) {
    auto it = obj.find(key);
    if (it == obj.end()) {
      if (required) fail(path + "." + key, "missing (required field)", Status::kNotFound);
      return nullptr;
    }
    return &*it;
  }
  std::int64_t get_int(const json& obj, const std::string& path, const char* key) {
    const json* v = member(obj, path, key, true);
    if (v == nullptr) return 0;
    if (!v->is_number_integer()) {
      fail(path + "." + key, "expected an integer, got " + type_name(*v));
      return 0;
    }
    if (v->is_number_unsigned() &&
        v->get<std::uint64_t>() >
            static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
      fail(path + "." + key, "expected a 64-bit integer, got " + v->dump(), Status::kOutOfRange);
      return 0;
    }
    return v->get<std::int64_t>();
  }
  double number(const json& v, const std::string& path) {
    if (!v.is_number()) {
      fail(path, "expected a number, got " + type_name(v));
      return 0.0;
    }
    const double d = v.get<double>();
    if (!std::isfinite(d)) fail(path, "expected a finite number, got " + v.dump());
    return d;
  }
  std::array<double, 4> get_bbox(const json& obj, const std::string& path) {
    std::array<double, 4> b{};
    const json* v = member(obj, path, "bbox", true);
    if (v == nullptr) return b;
    const std::string p = path + ".bbox";
    if (!v->is_array() || v->size() != 4) {
      fail(p, "expected 4 numbers, got " +
                  (v->is_array() ? std::to_string(v->size()) : type_name(*v)));
      return b;
    }
    for (std::size_t i = 0; i < 4; ++i) b[i] = number((*v)[i], p + "[" + std::to_string(i) + "]");
    if (ok_ && (b[2] < 0.0 || b[3] < 0.0)) {
      char buf[128];
      std::snprintf(buf, sizeof(buf), "expected width and height >= 0, got w=%g h=%g", b[2], b[3]);
      fail(p, buf, Status::kOutOfRange);
    }
    return b;
  }
  std::string get_string(const json& obj, const std::string& path, const char* key, bool required) {
    const json* v = member(obj, path, key, required);
    if (v == nullptr) return {};
    if (!v->is_string()) {
      fail(path + "." + key, "expected a string, got " + type_name(*v));
      return {};
    }
    return v->get<std::string>();
  }
  const json* get_array(const json& obj, const char* key) {
    const json* v = member(obj, "", key, false);
    if (v == nullptr) {
      fail(key, "missing (required field)", Status::kNotFound);
      return nullptr;
    }
    if (!v->is_array()) {
      fail(key, "expected an array, got " + type_name(*v));
      return nullptr;
    }
    return v;
  }
  bool expect_object(const json& v, const std::string& path) {
    if (v.is_object()) return true;
    fail(path, "expected an object, got " + type_name(v));
    return false;
  }

 private:
  std::string source_;
  bool ok_ = true;
  runtime::Error error_;
};

Expected<std::string> read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return runtime::make_error(Status::kIoError, path + ": cannot open for reading");
  std::ostringstream ss;
  ss << in.rdbuf();
  if (in.bad()) return runtime::make_error(Status::kIoError, path + ": read error");
  return ss.str();
}

Expected<json> parse_json(const std::string& text, const std::string& source) {
  json j = json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) {
    // Re-parse with exceptions only to get the position of the syntax error.
    std::string detail = "not valid JSON";
    try {
      const json unused = json::parse(text);
      (void)unused;
    } catch (const json::parse_error& e) {
      detail = std::string("not valid JSON (") + e.what() + ")";
    } catch (...) {
    }
    return runtime::make_error(Status::kParseError, source + ": " + detail);
  }
  return j;
}

std::string at(const char* array, std::size_t i) {
  return std::string(array) + "[" + std::to_string(i) + "]";
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Loading.

Result validate_coco_gt(const CocoGroundTruth& gt, const std::string& source) {
  Fields f(source);
  std::unordered_set<std::int64_t> images, cats, anns;
  for (std::size_t i = 0; i < gt.images.size() && f.ok(); ++i) {
    if (!images.insert(gt.images[i].id).second) {
      f.fail(at("images", i) + ".id", "duplicate image id " + std::to_string(gt.images[i].id),
             Status::kUnexpected);
    }
  }
  for (std::size_t i = 0; i < gt.categories.size() && f.ok(); ++i) {
    if (!cats.insert(gt.categories[i].id).second) {
      f.fail(at("categories", i) + ".id",
             "duplicate category id " + std::to_string(gt.categories[i].id), Status::kUnexpected);
    }
  }
  for (std::size_t i = 0; i < gt.annotations.size() && f.ok(); ++i) {
    const CocoAnnotation& a = gt.annotations[i];
    const std::string p = at("annotations", i);
    if (!anns.insert(a.id).second) {
      f.fail(p + ".id", "duplicate annotation id " + std::to_string(a.id), Status::kUnexpected);
    } else if (images.count(a.image_id) == 0) {
      f.fail(p + ".image_id",
             "expected the id of an entry of images, got " + std::to_string(a.image_id),
             Status::kNotFound);
    } else if (cats.count(a.category_id) == 0) {
      f.fail(p + ".category_id",
             "expected the id of an entry of categories, got " + std::to_string(a.category_id),
             Status::kNotFound);
    } else {
      bool finite = std::isfinite(a.area);
      for (double v : a.bbox) finite = finite && std::isfinite(v);
      if (!finite) {
        f.fail(p, "expected finite bbox and area", Status::kOutOfRange);
      } else if (a.bbox[2] < 0.0 || a.bbox[3] < 0.0) {
        char buf[128];
        std::snprintf(buf, sizeof(buf), "expected width and height >= 0, got w=%g h=%g", a.bbox[2],
                      a.bbox[3]);
        f.fail(p + ".bbox", buf, Status::kOutOfRange);
      }
    }
  }
  if (!f.ok()) return f.error();
  return {};
}

Expected<CocoGroundTruth> parse_coco_gt(const std::string& text, const std::string& source) {
  auto j = parse_json(text, source);
  if (!j) return j.error();
  Fields f(source);
  if (!f.expect_object(*j, "top level")) return f.error();
  CocoGroundTruth gt;
  const json* images = f.get_array(*j, "images");
  const json* anns = f.ok() ? f.get_array(*j, "annotations") : nullptr;
  const json* cats = f.ok() ? f.get_array(*j, "categories") : nullptr;
  if (!f.ok()) return f.error();
  for (std::size_t i = 0; i < images->size() && f.ok(); ++i) {
    const json& e = (*images)[i];
    const std::string p = at("images", i);
    if (!f.expect_object(e, p)) break;
    CocoImage im;
    im.id = f.get_int(e, p, "id");
    im.file_name = f.get_string(e, p, "file_name", false);
    gt.images.push_back(std::move(im));
  }
  for (std::size_t i = 0; i < cats->size() && f.ok(); ++i) {
    const json& e = (*cats)[i];
    const std::string p = at("categories", i);
    if (!f.expect_object(e, p)) break;
    CocoCategory c;
    c.id = f.get_int(e, p, "id");
    c.name = f.get_string(e, p, "name", true);
    gt.categories.push_back(std::move(c));
  }
  for (std::size_t i = 0; i < anns->size() && f.ok(); ++i) {
    const json& e = (*anns)[i];
    const std::string p = at("annotations", i);
    if (!f.expect_object(e, p)) break;
    CocoAnnotation a;
    a.id = f.get_int(e, p, "id");
    a.image_id = f.get_int(e, p, "image_id");
    a.category_id = f.get_int(e, p, "category_id");
    a.bbox = f.get_bbox(e, p);
    if (const json* area = f.member(e, p, "area", false); area != nullptr) {
      a.area = f.number(*area, p + ".area");
    } else {
      a.area = a.bbox[2] * a.bbox[3];
    }
    if (const json* c = f.member(e, p, "iscrowd", false); c != nullptr) {
      if (c->is_boolean()) {
        a.iscrowd = c->get<bool>();
      } else if (c->is_number_integer() &&
                 (c->get<std::int64_t>() == 0 || c->get<std::int64_t>() == 1)) {
        a.iscrowd = c->get<std::int64_t>() == 1;
      } else {
        f.fail(p + ".iscrowd", "expected 0 or 1, got " + type_name(*c));
      }
    }
    gt.annotations.push_back(a);
  }
  if (!f.ok()) return f.error();
  if (Result r = validate_coco_gt(gt, source); !r) return r.error();
  return gt;
}

Expected<CocoGroundTruth> load_coco_gt(const std::string& path) {
  auto text = read_file(path);
  if (!text) return text.error();
  return parse_coco_gt(*text, path);
}

Expected<std::vector<CocoDetection>> parse_coco_detections(const std::string& text,
                                                           const std::string& source,
                                                           const CocoGroundTruth& gt) {
  auto j = parse_json(text, source);
  if (!j) return j.error();
  Fields f(source);
  if (!j->is_array()) {
    f.fail("top level", "expected an array of detections, got " + type_name(*j));
    return f.error();
  }
  std::unordered_set<std::int64_t> images;
  for (const CocoImage& im : gt.images) images.insert(im.id);
  std::vector<CocoDetection> dets;
  dets.reserve(j->size());
  for (std::size_t i = 0; i < j->size() && f.ok(); ++i) {
    const json& e = (*j)[i];
    const std::string p = "[" + std::to_string(i) + "]";
    if (!f.expect_object(e, p)) break;
    CocoDetection d;
    d.image_id = f.get_int(e, p, "image_id");
    if (f.ok() && images.count(d.image_id) == 0) {
      f.fail(p + ".image_id",
             "expected the id of an image of the ground truth, got " + std::to_string(d.image_id),
             Status::kNotFound);
      break;
    }
    d.bbox = f.get_bbox(e, p);
    if (const json* s = f.member(e, p, "score", true); s != nullptr) {
      d.score = f.number(*s, p + ".score");
    }
    if (f.member(e, p, "category_id", false) != nullptr)
      d.category_id = f.get_int(e, p, "category_id");
    d.noun = f.get_string(e, p, "noun", false);
    if (d.noun.empty()) d.noun = f.get_string(e, p, "name", false);
    if (f.ok() && !d.category_id && d.noun.empty()) {
      f.fail(p, "expected a category_id or a non-empty noun (or name)", Status::kNotFound);
    }
    dets.push_back(std::move(d));
  }
  if (!f.ok()) return f.error();
  return dets;
}

Expected<std::vector<CocoDetection>> load_coco_detections(const std::string& path,
                                                          const CocoGroundTruth& gt) {
  auto text = read_file(path);
  if (!text) return text.error();
  return parse_coco_detections(*text, path, gt);
}

std::string coco_gt_to_json(const CocoGroundTruth& gt) {
  json j;
  j["images"] = json::array();
  for (const CocoImage& im : gt.images) {
    json e{{"id", im.id}};
    if (!im.file_name.empty()) e["file_name"] = im.file_name;
    j["images"].push_back(e);
  }
  j["categories"] = json::array();
  for (const CocoCategory& c : gt.categories)
    j["categories"].push_back({{"id", c.id}, {"name", c.name}});
  j["annotations"] = json::array();
  for (const CocoAnnotation& a : gt.annotations) {
    j["annotations"].push_back({{"id", a.id},
                                {"image_id", a.image_id},
                                {"category_id", a.category_id},
                                {"bbox", a.bbox},
                                {"area", a.area},
                                {"iscrowd", a.iscrowd ? 1 : 0}});
  }
  return j.dump();
}

std::string coco_detections_to_json(const std::vector<CocoDetection>& dets) {
  json j = json::array();
  for (const CocoDetection& d : dets) {
    json e{{"image_id", d.image_id}, {"bbox", d.bbox}, {"score", d.score}};
    if (d.category_id) e["category_id"] = *d.category_id;
    if (!d.noun.empty()) e["noun"] = d.noun;
    j.push_back(e);
  }
  return j.dump();
}

// ---------------------------------------------------------------------------------------------
// Nouns.

std::string normalize_noun(const std::string& s) {
  std::string out;
  out.reserve(s.size());
  bool pending_space = false;
  for (char ch : s) {
    const auto c = static_cast<unsigned char>(ch);
    if (std::isspace(c) || c == '_') {
      pending_space = !out.empty();
      continue;
    }
    if (pending_space) out.push_back(' ');
    pending_space = false;
    out.push_back(static_cast<char>(std::tolower(c)));
  }
  return out;
}

std::uint32_t SynonymSets::add_set(const std::vector<std::string>& lemmas) {
  const std::uint32_t id = n_sets_++;
  for (const std::string& l : lemmas) {
    std::vector<std::uint32_t>& v = sets_of_[normalize_noun(l)];
    if (v.empty() || v.back() != id) v.push_back(id);
  }
  return id;
}

void SynonymSets::add_hypernym(std::uint32_t hyponym, std::uint32_t hypernym) {
  neighbours_[hyponym].push_back(hypernym);
  neighbours_[hypernym].push_back(hyponym);
}

bool SynonymSets::are_close(const std::string& a, const std::string& b) const {
  auto ia = sets_of_.find(normalize_noun(a));
  auto ib = sets_of_.find(normalize_noun(b));
  if (ia == sets_of_.end() || ib == sets_of_.end()) return false;
  for (std::uint32_t x : ia->second) {
    auto nx = neighbours_.find(x);
    if (nx == neighbours_.end()) continue;
    for (std::uint32_t y : ib->second) {
      if (std::find(nx->second.begin(), nx->second.end(), y) != nx->second.end()) return true;
    }
  }
  return false;
}

bool SynonymSets::are_synonyms(const std::string& a, const std::string& b) const {
  auto ia = sets_of_.find(normalize_noun(a));
  auto ib = sets_of_.find(normalize_noun(b));
  if (ia == sets_of_.end() || ib == sets_of_.end()) return false;
  for (std::uint32_t x : ia->second) {
    if (std::find(ib->second.begin(), ib->second.end(), x) != ib->second.end()) return true;
  }
  return false;
}

Expected<SynonymSets> SynonymSets::load_wordnet_data(const std::string& path) {
  std::ifstream in(path);
  if (!in) return runtime::make_error(Status::kIoError, path + ": cannot open for reading");
  SynonymSets s;
  std::string line;
  std::size_t line_no = 0;
  std::vector<std::string> lemmas;
  std::unordered_map<std::string, std::uint32_t> id_of_offset;
  std::vector<std::pair<std::uint32_t, std::string>> hypernym_offsets;  // (set, hypernym offset)
  while (std::getline(in, line)) {
    ++line_no;
    if (line.empty() || line[0] == ' ') continue;  // licence header
    std::istringstream ls(line);
    std::string offset, lex_filenum, ss_type, w_cnt_hex;
    ls >> offset >> lex_filenum >> ss_type >> w_cnt_hex;
    char* end = nullptr;
    const long w_cnt = ls ? std::strtol(w_cnt_hex.c_str(), &end, 16) : -1;
    if (!ls || end == nullptr || *end != '\0' || w_cnt <= 0) {
      return runtime::make_error(
          Status::kParseError,
          path + ": line " + std::to_string(line_no) +
              ": expected 'offset lex_filenum ss_type w_cnt(hex) word lex_id ...', got '" +
              line.substr(0, 80) + "'");
    }
    lemmas.clear();
    for (long w = 0; w < w_cnt; ++w) {
      std::string word, lex_id;
      if (!(ls >> word >> lex_id)) {
        return runtime::make_error(Status::kParseError, path + ": line " + std::to_string(line_no) +
                                                            ": expected " + std::to_string(w_cnt) +
                                                            " words, got " + std::to_string(w));
      }
      // Adjective markers like "(a)" appear only in data.adj; strip them anyway.
      if (const std::size_t paren = word.find('('); paren != std::string::npos) word.resize(paren);
      lemmas.push_back(word);
    }
    const std::uint32_t id = s.add_set(lemmas);
    id_of_offset[offset] = id;
    // p_cnt (3-digit decimal), then p_cnt x "pointer_symbol synset_offset pos source/target".
    std::string p_cnt_text;
    if (ls >> p_cnt_text) {
      const long p_cnt = std::strtol(p_cnt_text.c_str(), &end, 10);
      for (long p = 0; *end == '\0' && p < p_cnt; ++p) {
        std::string sym, target, pos, st;
        if (!(ls >> sym >> target >> pos >> st)) break;
        if ((sym == "@" || sym == "@i") && pos == "n") hypernym_offsets.emplace_back(id, target);
      }
    }
  }
  for (const auto& [set, target] : hypernym_offsets) {
    auto it = id_of_offset.find(target);
    if (it != id_of_offset.end()) s.add_hypernym(set, it->second);
  }
  if (in.bad()) return runtime::make_error(Status::kIoError, path + ": read error");
  if (s.size() == 0) {
    return runtime::make_error(Status::kParseError,
                               path + ": no synsets (is it a WordNet data file?)");
  }
  return s;
}

CciResult evaluate_cci(const CocoGroundTruth& gt, const std::vector<CocoDetection>& dets,
                       const SynonymSets* wordnet) {
  std::unordered_map<std::int64_t, std::string> cat_name;
  for (const CocoCategory& c : gt.categories) cat_name[c.id] = normalize_noun(c.name);
  std::unordered_map<std::int64_t, std::vector<const CocoDetection*>> by_image;
  for (const CocoDetection& d : dets) by_image[d.image_id].push_back(&d);
  CciResult r;
  double points = 0.0;
  for (const CocoAnnotation& a : gt.annotations) {
    if (a.iscrowd) continue;
    ++r.objects;
    const CocoDetection* best = nullptr;
    for (const CocoDetection* d : by_image[a.image_id]) {
      if (coco_box_iou(d->bbox, a.bbox, false) < 0.5) continue;
      if (best == nullptr || d->score > best->score) best = d;
    }
    if (best == nullptr) {
      ++r.missed;
      continue;
    }
    std::string noun = normalize_noun(best->noun);
    if (noun.empty() && best->category_id) {
      auto it = cat_name.find(*best->category_id);
      if (it != cat_name.end()) noun = it->second;
    }
    const std::string& truth = cat_name[a.category_id];
    if (noun.empty()) {
      ++r.unlabeled;
      ++r.incorrect;
    } else if (noun == truth || (wordnet != nullptr && wordnet->are_synonyms(noun, truth))) {
      ++r.correct;
      points += 1.0;
    } else if (wordnet != nullptr && wordnet->are_close(noun, truth)) {
      ++r.close;
      points += 0.5;
    } else {
      ++r.incorrect;
    }
  }
  if (r.objects > 0) r.accuracy = points / static_cast<double>(r.objects);
  if (r.objects > r.missed) {
    r.accuracy_detected = points / static_cast<double>(r.objects - r.missed);
  }
  return r;
}

NounMatchStats resolve_detection_nouns(const CocoGroundTruth& gt, const SynonymSets* synonyms,
                                       std::vector<CocoDetection>* dets) {
  std::vector<const CocoCategory*> cats;
  for (const CocoCategory& c : gt.categories) cats.push_back(&c);
  std::stable_sort(cats.begin(), cats.end(),
                   [](const CocoCategory* a, const CocoCategory* b) { return a->id < b->id; });
  std::vector<std::string> names;
  std::unordered_set<std::int64_t> ids;
  for (const CocoCategory* c : cats) {
    names.push_back(normalize_noun(c->name));
    ids.insert(c->id);
  }
  NounMatchStats st;
  for (CocoDetection& d : *dets) {
    if (d.category_id && ids.count(*d.category_id) != 0) continue;
    if (d.noun.empty()) continue;
    const std::string n = normalize_noun(d.noun);
    bool found = false;
    for (std::size_t k = 0; k < cats.size() && !found; ++k) {
      if (names[k] == n) {
        d.category_id = cats[k]->id;
        ++st.exact;
        found = true;
      }
    }
    for (std::size_t k = 0; k < cats.size() && !found && synonyms != nullptr; ++k) {
      if (synonyms->are_synonyms(n, names[k])) {
        d.category_id = cats[k]->id;
        ++st.synonym;
        found = true;
      }
    }
    if (!found) ++st.unmatched;
  }
  return st;
}

// ---------------------------------------------------------------------------------------------
// Evaluation.

std::array<double, kCocoNumIou> coco_iou_thresholds() {
  // numpy linspace: step = (stop - start) / div; y = i * step + start; y[-1] = stop.
  std::array<double, kCocoNumIou> t{};
  const double start = 0.5, stop = 0.95;
  const double step = (stop - start) / (kCocoNumIou - 1);
  for (int i = 0; i < kCocoNumIou; ++i) t[i] = static_cast<double>(i) * step + start;
  t[kCocoNumIou - 1] = stop;
  return t;
}

std::array<double, kCocoNumRecall> coco_recall_thresholds() {
  std::array<double, kCocoNumRecall> r{};
  const double step = (1.0 - 0.0) / (kCocoNumRecall - 1);
  for (int i = 0; i < kCocoNumRecall; ++i) r[i] = static_cast<double>(i) * step + 0.0;
  r[kCocoNumRecall - 1] = 1.0;
  return r;
}

double coco_box_iou(const std::array<double, 4>& d, const std::array<double, 4>& g, bool crowd) {
  // maskApi.c bbIou, same operation order.
  const double ga = g[2] * g[3];
  const double da = d[2] * d[3];
  const double w = std::fmin(d[2] + d[0], g[2] + g[0]) - std::fmax(d[0], g[0]);
  if (w <= 0) return 0.0;
  const double h = std::fmin(d[3] + d[1], g[3] + g[1]) - std::fmax(d[1], g[1]);
  if (h <= 0) return 0.0;
  const double i = w * h;
  const double u = crowd ? da : da + ga - i;
  return i / u;
}

double numpy_pairwise_sum(const double* a, std::size_t n) {
  constexpr std::size_t kBlock = 128;  // PW_BLOCKSIZE
  if (n < 8) {
    double res = 0.;
    for (std::size_t i = 0; i < n; ++i) res += a[i];
    return res;
  }
  if (n <= kBlock) {
    double r[8];
    for (int j = 0; j < 8; ++j) r[j] = a[j];
    std::size_t i = 8;
    for (; i < n - (n % 8); i += 8) {
      for (int j = 0; j < 8; ++j) r[j] += a[i + j];
    }
    double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) res += a[i];
    return res;
  }
  std::size_t n2 = n / 2;
  n2 -= n2 % 8;
  return numpy_pairwise_sum(a, n2) + numpy_pairwise_sum(a + n2, n - n2);
}

namespace {

constexpr double kAreaRng[kCocoNumArea][2] = {
    {0.0, 1e10}, {0.0, 32.0 * 32.0}, {32.0 * 32.0, 96.0 * 96.0}, {96.0 * 96.0, 1e10}};
constexpr int kMaxDets[kCocoNumMaxDet] = {1, 10, 100};

struct EvalImg {
  bool valid = false;
  std::vector<double> dt_scores;     // [D], score-sorted
  std::vector<std::int64_t> dtm;     // [T][D] matched GT id (0 = none)
  std::vector<unsigned char> dt_ig;  // [T][D]
  std::vector<unsigned char> gt_ig;  // [G], sorted non-ignored first
};

// Index lists of the GTs and dets of one (image, category) cell.
struct Cell {
  std::vector<std::size_t> gt;
  std::vector<std::size_t> dt;
};

std::vector<std::size_t> stable_order_desc(const std::vector<double>& scores) {
  std::vector<std::size_t> o(scores.size());
  std::iota(o.begin(), o.end(), 0);
  // np.argsort(-score, kind='mergesort'): ascending in -score, stable.
  std::stable_sort(o.begin(), o.end(),
                   [&](std::size_t a, std::size_t b) { return -scores[a] < -scores[b]; });
  return o;
}

double mean_valid(const std::vector<double>& v) {
  std::vector<double> s;
  for (double x : v) {
    if (x > -1) s.push_back(x);
  }
  if (s.empty()) return -1.0;
  return numpy_pairwise_sum(s.data(), s.size()) / static_cast<double>(s.size());
}

}  // namespace

CocoEvalResult evaluate_coco(const CocoGroundTruth& gt, const std::vector<CocoDetection>& dets,
                             const CocoEvalParams& params) {
  CocoEvalResult res;
  res.use_cats = params.use_cats;
  res.iou_thrs = coco_iou_thresholds();
  res.rec_thrs = coco_recall_thresholds();
  constexpr int T = kCocoNumIou, R = kCocoNumRecall, A = kCocoNumArea, M = kCocoNumMaxDet;

  std::vector<std::int64_t> img_ids;
  for (const CocoImage& im : gt.images) img_ids.push_back(im.id);
  std::sort(img_ids.begin(), img_ids.end());
  img_ids.erase(std::unique(img_ids.begin(), img_ids.end()), img_ids.end());
  std::vector<std::int64_t> cat_ids;
  for (const CocoCategory& c : gt.categories) cat_ids.push_back(c.id);
  std::sort(cat_ids.begin(), cat_ids.end());
  cat_ids.erase(std::unique(cat_ids.begin(), cat_ids.end()), cat_ids.end());
  const std::size_t I = img_ids.size();
  const std::size_t K0 = cat_ids.size();

  auto img_index = [&](std::int64_t id) -> std::ptrdiff_t {
    auto it = std::lower_bound(img_ids.begin(), img_ids.end(), id);
    return (it != img_ids.end() && *it == id) ? it - img_ids.begin() : -1;
  };
  auto cat_index = [&](std::int64_t id) -> std::ptrdiff_t {
    auto it = std::lower_bound(cat_ids.begin(), cat_ids.end(), id);
    return (it != cat_ids.end() && *it == id) ? it - cat_ids.begin() : -1;
  };

  // cells[k0 * I + i], file order within each cell (as _prepare's defaultdicts).
  std::vector<Cell> cells(K0 * I);
  for (std::size_t n = 0; n < gt.annotations.size(); ++n) {
    const auto i = img_index(gt.annotations[n].image_id);
    const auto k = cat_index(gt.annotations[n].category_id);
    if (i >= 0 && k >= 0) cells[static_cast<std::size_t>(k) * I + i].gt.push_back(n);
  }
  for (std::size_t n = 0; n < dets.size(); ++n) {
    if (!dets[n].category_id) continue;
    const auto i = img_index(dets[n].image_id);
    const auto k = cat_index(*dets[n].category_id);
    if (i >= 0 && k >= 0) cells[static_cast<std::size_t>(k) * I + i].dt.push_back(n);
  }
  // Evaluated categories: each GT category, or one pooled one (catId -1).
  std::vector<Cell> eval_cells;
  if (params.use_cats) {
    eval_cells = std::move(cells);
    res.cat_ids = cat_ids;
  } else {
    eval_cells.resize(I);
    for (std::size_t i = 0; i < I; ++i) {
      for (std::size_t k = 0; k < K0; ++k) {
        const Cell& c = cells[k * I + i];
        eval_cells[i].gt.insert(eval_cells[i].gt.end(), c.gt.begin(), c.gt.end());
        eval_cells[i].dt.insert(eval_cells[i].dt.end(), c.dt.begin(), c.dt.end());
      }
    }
    res.cat_ids = {-1};
  }
  const std::size_t K = res.cat_ids.size();
  const int max_det = kMaxDets[M - 1];

  // evaluateImg for every (k, a, i): evalImgs[(k * A + a) * I + i].
  std::vector<EvalImg> eval_imgs(K * A * I);
  for (std::size_t k = 0; k < K; ++k) {
    for (std::size_t i = 0; i < I; ++i) {
      const Cell& cell = eval_cells[k * I + i];
      if (cell.gt.empty() && cell.dt.empty()) continue;
      // computeIoU: dets score-sorted and truncated to maxDets[-1]; ious[d][g] in GT file order.
      std::vector<double> scores;
      for (std::size_t n : cell.dt) scores.push_back(dets[n].score);
      std::vector<std::size_t> dorder = stable_order_desc(scores);
      if (dorder.size() > static_cast<std::size_t>(max_det)) dorder.resize(max_det);
      const std::size_t D = dorder.size();
      const std::size_t G = cell.gt.size();
      std::vector<double> ious(D * G);
      for (std::size_t d = 0; d < D; ++d) {
        const CocoDetection& det = dets[cell.dt[dorder[d]]];
        for (std::size_t g = 0; g < G; ++g) {
          const CocoAnnotation& ann = gt.annotations[cell.gt[g]];
          ious[d * G + g] = coco_box_iou(det.bbox, ann.bbox, ann.iscrowd);
        }
      }
      for (int a = 0; a < A; ++a) {
        const double lo = kAreaRng[a][0], hi = kAreaRng[a][1];
        std::vector<unsigned char> ig(G);
        for (std::size_t g = 0; g < G; ++g) {
          const CocoAnnotation& ann = gt.annotations[cell.gt[g]];
          ig[g] = (ann.iscrowd || ann.area < lo || ann.area > hi) ? 1 : 0;
        }
        std::vector<std::size_t> gorder(G);
        std::iota(gorder.begin(), gorder.end(), 0);
        std::stable_sort(gorder.begin(), gorder.end(),
                         [&](std::size_t x, std::size_t y) { return ig[x] < ig[y]; });
        EvalImg& e = eval_imgs[(k * A + a) * I + i];
        e.valid = true;
        e.gt_ig.resize(G);
        for (std::size_t g = 0; g < G; ++g) e.gt_ig[g] = ig[gorder[g]];
        e.dt_scores.resize(D);
        for (std::size_t d = 0; d < D; ++d) e.dt_scores[d] = dets[cell.dt[dorder[d]]].score;
        e.dtm.assign(T * D, 0);
        e.dt_ig.assign(T * D, 0);
        std::vector<std::int64_t> gtm(T * G, 0);  // matched det id (1-based file index)
        if (D > 0 && G > 0) {
          for (int t = 0; t < T; ++t) {
            for (std::size_t d = 0; d < D; ++d) {
              double iou = std::min(res.iou_thrs[t], 1 - 1e-10);
              std::ptrdiff_t m = -1;
              for (std::size_t g = 0; g < G; ++g) {
                const CocoAnnotation& ann = gt.annotations[cell.gt[gorder[g]]];
                if (gtm[t * G + g] > 0 && !ann.iscrowd) continue;
                if (m > -1 && e.gt_ig[m] == 0 && e.gt_ig[g] == 1) break;
                const double v = ious[d * G + gorder[g]];
                if (v < iou) continue;
                iou = v;
                m = static_cast<std::ptrdiff_t>(g);
              }
              if (m == -1) continue;
              e.dt_ig[t * D + d] = e.gt_ig[m];
              e.dtm[t * D + d] = gt.annotations[cell.gt[gorder[m]]].id;
              gtm[t * G + m] = static_cast<std::int64_t>(cell.dt[dorder[d]]) + 1;
            }
          }
        }
        for (std::size_t d = 0; d < D; ++d) {
          const auto& b = dets[cell.dt[dorder[d]]].bbox;
          const double area = b[2] * b[3];
          const bool outside = area < lo || area > hi;
          for (int t = 0; t < T; ++t) {
            if (e.dtm[t * D + d] == 0 && outside) e.dt_ig[t * D + d] = 1;
          }
        }
      }
    }
  }

  // accumulate.
  res.precision.assign(static_cast<std::size_t>(T) * R * K * A * M, -1.0);
  res.recall.assign(static_cast<std::size_t>(T) * K * A * M, -1.0);
  const double eps = std::numeric_limits<double>::epsilon();  // np.spacing(1)
  for (std::size_t k = 0; k < K; ++k) {
    for (int a = 0; a < A; ++a) {
      for (int mi = 0; mi < M; ++mi) {
        const std::size_t md = static_cast<std::size_t>(kMaxDets[mi]);
        std::vector<double> sc;
        std::vector<const EvalImg*> es;
        std::vector<std::pair<const EvalImg*, std::size_t>> src;  // (image, det index)
        std::size_t npig = 0;
        for (std::size_t i = 0; i < I; ++i) {
          const EvalImg& e = eval_imgs[(k * A + a) * I + i];
          if (!e.valid) continue;
          es.push_back(&e);
          const std::size_t n = std::min(md, e.dt_scores.size());
          for (std::size_t d = 0; d < n; ++d) {
            sc.push_back(e.dt_scores[d]);
            src.emplace_back(&e, d);
          }
          for (unsigned char g : e.gt_ig) npig += g == 0 ? 1 : 0;
        }
        if (es.empty() || npig == 0) continue;
        const std::vector<std::size_t> order = stable_order_desc(sc);
        const std::size_t nd = order.size();
        std::vector<double> rc(nd), pr(nd);
        for (int t = 0; t < T; ++t) {
          double tp = 0, fp = 0;
          for (std::size_t j = 0; j < nd; ++j) {
            const auto& [e, d] = src[order[j]];
            const std::size_t D = e->dt_scores.size();
            const bool matched = e->dtm[t * D + d] != 0;
            const bool ignored = e->dt_ig[t * D + d] != 0;
            if (matched && !ignored) tp += 1;
            if (!matched && !ignored) fp += 1;
            rc[j] = tp / static_cast<double>(npig);
            pr[j] = tp / (fp + tp + eps);
          }
          const std::size_t ridx = (static_cast<std::size_t>(t) * K + k) * A + a;
          res.recall[ridx * M + mi] = nd > 0 ? rc[nd - 1] : 0.0;
          for (std::size_t j = nd - 1; nd > 0 && j > 0; --j) {
            if (pr[j] > pr[j - 1]) pr[j - 1] = pr[j];
          }
          for (int r = 0; r < R; ++r) {
            // searchsorted(rc, r, side='left'): first j with rc[j] >= r.
            const auto it = std::lower_bound(rc.begin(), rc.end(), res.rec_thrs[r]);
            const std::size_t j = static_cast<std::size_t>(it - rc.begin());
            const std::size_t pidx =
                (((static_cast<std::size_t>(t) * R + r) * K + k) * A + a) * M + mi;
            if (j >= nd) {
              for (int r2 = r; r2 < R; ++r2) {
                res.precision[(((static_cast<std::size_t>(t) * R + r2) * K + k) * A + a) * M + mi] =
                    0.0;
              }
              break;
            }
            res.precision[pidx] = pr[j];
          }
        }
      }
    }
  }

  // summarize.
  auto summarize = [&](bool ap, int t_sel, int a, int mi) -> double {
    std::vector<double> s;
    for (int t = 0; t < T; ++t) {
      if (t_sel >= 0 && t != t_sel) continue;
      if (ap) {
        for (int r = 0; r < R; ++r) {
          for (std::size_t k = 0; k < K; ++k) s.push_back(res.precision_at(t, r, k, a, mi));
        }
      } else {
        for (std::size_t k = 0; k < K; ++k) s.push_back(res.recall_at(t, k, a, mi));
      }
    }
    return mean_valid(s);
  };
  auto iou_index = [&](double thr) {
    for (int t = 0; t < T; ++t) {
      if (res.iou_thrs[t] == thr) return t;
    }
    return -2;  // np.where finds nothing: an empty selection, summary -1
  };
  auto sel = [&](bool ap, double thr, int a, int mi) {
    if (thr < 0) return summarize(ap, -1, a, mi);
    const int t = iou_index(thr);
    return t < 0 ? -1.0 : summarize(ap, t, a, mi);
  };
  res.stats[0] = sel(true, -1, 0, 2);
  res.stats[1] = sel(true, .5, 0, 2);
  res.stats[2] = sel(true, .75, 0, 2);
  res.stats[3] = sel(true, -1, 1, 2);
  res.stats[4] = sel(true, -1, 2, 2);
  res.stats[5] = sel(true, -1, 3, 2);
  res.stats[6] = sel(false, -1, 0, 0);
  res.stats[7] = sel(false, -1, 0, 1);
  res.stats[8] = sel(false, -1, 0, 2);
  res.stats[9] = sel(false, -1, 1, 2);
  res.stats[10] = sel(false, -1, 2, 2);
  res.stats[11] = sel(false, -1, 3, 2);

  res.per_category_ap.resize(K);
  for (std::size_t k = 0; k < K; ++k) {
    std::vector<double> s;
    for (int t = 0; t < T; ++t) {
      for (int r = 0; r < R; ++r) s.push_back(res.precision_at(t, r, k, 0, 2));
    }
    res.per_category_ap[k] = mean_valid(s);
  }
  return res;
}

std::array<double, kCocoNumRecall> CocoEvalResult::mean_precision_curve(int t) const {
  std::array<double, kCocoNumRecall> c{};
  for (int r = 0; r < kCocoNumRecall; ++r) {
    std::vector<double> s;
    for (std::size_t k = 0; k < num_cats(); ++k) s.push_back(precision_at(t, r, k, 0, 2));
    c[r] = mean_valid(s);
  }
  return c;
}

std::string format_coco_summary(const CocoEvalResult& r) {
  struct Line {
    bool ap;
    const char* iou;
    const char* area;
    int max_det;
  };
  static constexpr Line kLines[12] = {
      {true, "0.50:0.95", "all", 100},     {true, "0.50", "all", 100},
      {true, "0.75", "all", 100},          {true, "0.50:0.95", "small", 100},
      {true, "0.50:0.95", "medium", 100},  {true, "0.50:0.95", "large", 100},
      {false, "0.50:0.95", "all", 1},      {false, "0.50:0.95", "all", 10},
      {false, "0.50:0.95", "all", 100},    {false, "0.50:0.95", "small", 100},
      {false, "0.50:0.95", "medium", 100}, {false, "0.50:0.95", "large", 100}};
  std::string out;
  char buf[160];
  for (int i = 0; i < 12; ++i) {
    const Line& l = kLines[i];
    // ' {:<18} {} @[ IoU={:<9} | area={:>6s} | maxDets={:>3d} ] = {:0.3f}'
    std::snprintf(buf, sizeof(buf), " %-18s %s @[ IoU=%-9s | area=%6s | maxDets=%3d ] = %0.3f\n",
                  l.ap ? "Average Precision" : "Average Recall", l.ap ? "(AP)" : "(AR)", l.iou,
                  l.area, l.max_det, r.stats[i]);
    out += buf;
  }
  return out;
}

}  // namespace anomnovic::component
