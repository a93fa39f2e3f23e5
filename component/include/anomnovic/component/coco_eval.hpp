// coco_eval.hpp: COCO bbox evaluation with the exact semantics of pycocotools' COCOeval
// (cocodataset/cocoapi PythonAPI/pycocotools/cocoeval.py + coco.py loadRes + maskApi.c bbIou),
// as specified in docs models.md §4; plus loaders for COCO JSON files and the mapping of
// free-form detection nouns to GT categories (exact name, then WordNet synonym).
//
//   auto gt = load_coco_gt("gt.json");                    // Expected<CocoGroundTruth>
//   auto dets = load_coco_detections("dets.json", *gt);   // Expected<std::vector<CocoDetection>>
//   CocoEvalResult r = evaluate_coco(*gt, *dets, CocoEvalParams{});
//   std::fputs(format_coco_summary(r).c_str(), stdout);  // the 12 lines pycocotools prints
//
// Semantics reproduced (pycocotools, bbox):
// - imgIds = sorted GT image ids, catIds = sorted GT category ids. Detections whose category is
//   not a GT category (or that carry no category) are never evaluated.
// - IoU thresholds: numpy linspace(0.5, 0.95, 10) (t_8 = 0.8999999999999999); recall points
//   linspace(0, 1, 101); maxDets {1, 10, 100}; areas all [0,1e10], small [0,32²],
//   medium [32²,96²], large [96²,1e10] (outside iff area < lo or area > hi).
// - IoU = inter / (area_d + area_g - inter), or inter / area_d for a crowd GT (bbIou, in double).
// - Matching, accumulation and the 12 summary stats as cocoeval.py, with stable (mergesort)
//   orders, eps = 2.220446049250313e-16 and numpy's pairwise summation for the means.
// - A matched GT is recorded by its annotation id, and (as in pycocotools) a detection matched
//   to a GT whose id is 0 counts as unmatched. COCO ids start at 1.
// - use_cats = false (class-agnostic): per image, the GTs and detections of all GT categories
//   are pooled (in category-id order, then file order) into one category.
// Differences, all on inputs pycocotools would crash on or silently mis-handle: duplicate
// image / category / annotation ids, GT annotations naming unknown images or categories,
// non-finite numbers and boxes with negative width or height are load errors. A GT annotation
// without "area" gets area = w*h (pycocotools raises KeyError).
//
// Errors (Expected) name the file, the field path and expected vs got, e.g.
// "gt.json: annotations[3].bbox: expected 4 numbers, got 3". Nothing here throws.
#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <unordered_map>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

struct CocoImage {
  std::int64_t id = 0;
  std::string file_name;  // optional in the file
};

struct CocoCategory {
  std::int64_t id = 0;
  std::string name;
};

struct CocoAnnotation {
  std::int64_t id = 0;
  std::int64_t image_id = 0;
  std::int64_t category_id = 0;
  std::array<double, 4> bbox{};  // x, y, w, h (w, h >= 0)
  double area = 0.0;
  bool iscrowd = false;
};

struct CocoGroundTruth {
  std::vector<CocoImage> images;
  std::vector<CocoCategory> categories;
  std::vector<CocoAnnotation> annotations;  // file order
};

struct CocoDetection {
  std::int64_t image_id = 0;
  std::optional<std::int64_t> category_id;  // empty: only a noun (see resolve_detection_nouns)
  std::array<double, 4> bbox{};
  double score = 0.0;
  std::string noun;  // "noun" or "name" field; empty if absent
};

// Checks ids, references and boxes (see the header comment). `source` names the data in errors.
runtime::Result validate_coco_gt(const CocoGroundTruth& gt, const std::string& source);

// {"images": [{"id", ...}], "annotations": [{"id", "image_id", "category_id", "bbox",
// "area"?, "iscrowd"?}], "categories": [{"id", "name"}]}; unknown fields are ignored.
runtime::Expected<CocoGroundTruth> parse_coco_gt(const std::string& text,
                                                 const std::string& source);
runtime::Expected<CocoGroundTruth> load_coco_gt(const std::string& path);

// A JSON array of {"image_id", "bbox", "score", "category_id"?, "noun"? | "name"?}; each entry
// needs a category_id or a noun. Every image_id must be a GT image (pycocotools asserts this).
runtime::Expected<std::vector<CocoDetection>> parse_coco_detections(const std::string& text,
                                                                    const std::string& source,
                                                                    const CocoGroundTruth& gt);
runtime::Expected<std::vector<CocoDetection>> load_coco_detections(const std::string& path,
                                                                   const CocoGroundTruth& gt);

// Serialisation (what the loaders read back), for tests and tools.
std::string coco_gt_to_json(const CocoGroundTruth& gt);
std::string coco_detections_to_json(const std::vector<CocoDetection>& dets);

// Lowercase (ASCII), '_' as space, runs of whitespace collapsed to one space, trimmed.
std::string normalize_noun(const std::string& s);

// Synonym sets: each set is a list of normalised lemmas. Loaded from a WordNet data file
// (data.noun of WordNet 3.0, e.g. Debian wordnet-base /usr/share/wordnet/data.noun: one synset
// per line, "offset lex_filenum ss_type w_cnt(hex) word lex_id [word lex_id ...] ...";
// lines starting with a space are the licence header) or built by hand.
class SynonymSets {
 public:
  // Also reads the hypernym pointers ("@" and instance "@i") between noun synsets.
  static runtime::Expected<SynonymSets> load_wordnet_data(const std::string& path);
  // Returns the new set's id (0, 1, ... in order).
  std::uint32_t add_set(const std::vector<std::string>& lemmas);
  // Set `hypernym` is a direct hypernym of set `hyponym` (ids from add_set).
  void add_hypernym(std::uint32_t hyponym, std::uint32_t hypernym);
  // True iff a and b (normalised here) are lemmas of one common set.
  bool are_synonyms(const std::string& a, const std::string& b) const;
  // True iff some set of a is a direct hypernym or a direct hyponym of some set of b.
  bool are_close(const std::string& a, const std::string& b) const;
  std::size_t size() const noexcept { return n_sets_; }

 private:
  std::unordered_map<std::string, std::vector<std::uint32_t>> sets_of_;       // lemma -> set ids
  std::unordered_map<std::uint32_t, std::vector<std::uint32_t>> neighbours_;  // hyper + hypo
  std::uint32_t n_sets_ = 0;
};

// For each detection whose category_id is empty or not a GT category and that has a noun: the
// first GT category (in sorted-id order) whose normalised name equals the normalised noun;
// failing that, the first one that is a synonym (if `synonyms` is non-null). Unmatched
// detections keep their category (so they are not evaluated). Returns how many were mapped.
struct NounMatchStats {
  std::size_t exact = 0;
  std::size_t synonym = 0;
  std::size_t unmatched = 0;  // had a noun, no valid category, and no match
};
NounMatchStats resolve_detection_nouns(const CocoGroundTruth& gt, const SynonymSets* synonyms,
                                       std::vector<CocoDetection>* dets);

struct CocoEvalParams {
  bool use_cats = true;
};

inline constexpr int kCocoNumIou = 10;
inline constexpr int kCocoNumRecall = 101;
inline constexpr int kCocoNumArea = 4;    // all, small, medium, large
inline constexpr int kCocoNumMaxDet = 3;  // 1, 10, 100
inline constexpr const char* kCocoStatNames[12] = {"AP",  "AP50", "AP75",  "APs", "APm", "APl",
                                                   "AR1", "AR10", "AR100", "ARs", "ARm", "ARl"};

// numpy linspace(0.5, 0.95, 10) and linspace(0, 1, 101), bit-exact.
std::array<double, kCocoNumIou> coco_iou_thresholds();
std::array<double, kCocoNumRecall> coco_recall_thresholds();

// bbIou of maskApi.c for one pair.
double coco_box_iou(const std::array<double, 4>& d, const std::array<double, 4>& g, bool crowd);

struct CocoEvalResult {
  bool use_cats = true;
  std::vector<std::int64_t> cat_ids;  // sorted GT category ids; {-1} when class-agnostic
  std::array<double, kCocoNumIou> iou_thrs{};
  std::array<double, kCocoNumRecall> rec_thrs{};
  // precision[T][R][K][A][M] and recall[T][K][A][M] as cocoeval's eval dict; -1 = no entry.
  std::vector<double> precision;
  std::vector<double> recall;
  std::array<double, 12> stats{};       // AP, AP50, AP75, APs, APm, APl, AR1, AR10, AR100, ARs..l
  std::vector<double> per_category_ap;  // IoU .50:.95, area all, maxDets 100; -1 = no GT

  std::size_t num_cats() const noexcept { return cat_ids.size(); }
  double precision_at(int t, int r, std::size_t k, int a, int m) const {
    return precision[(((static_cast<std::size_t>(t) * kCocoNumRecall + r) * num_cats() + k) *
                          kCocoNumArea +
                      a) *
                         kCocoNumMaxDet +
                     m];
  }
  double recall_at(int t, std::size_t k, int a, int m) const {
    return recall[((static_cast<std::size_t>(t) * num_cats() + k) * kCocoNumArea + a) *
                      kCocoNumMaxDet +
                  m];
  }
  // Precision at the 101 recall points for IoU index t (area all, maxDets 100), averaged over
  // the categories with an entry; all -1 if none has one.
  std::array<double, kCocoNumRecall> mean_precision_curve(int t) const;
};

// `gt` must satisfy validate_coco_gt; detections of unknown images are skipped.
CocoEvalResult evaluate_coco(const CocoGroundTruth& gt, const std::vector<CocoDetection>& dets,
                             const CocoEvalParams& params);

// The 12 lines COCOeval.summarize() prints, each ending in '\n'.
std::string format_coco_summary(const CocoEvalResult& r);

// NOVIC-style correct / close / incorrect scoring of detections' nouns (models.md §1.10), as an
// automatic stand-in for NOVIC's manual annotation. Per non-crowd GT object: the highest-scoring
// detection of its image with box IoU >= 0.5 (categories ignored; ties: first in file order)
// names it with its noun (or, without a noun, its category's name). Correct: the normalised
// noun equals the GT category name or is its synonym (a shared WordNet synset); close: a synset
// of one is a direct hypernym or hyponym of a synset of the other; otherwise incorrect. No such
// detection: missed. Points 1 / 0.5 / 0 (NOVIC's primary weights); accuracy = points / objects,
// accuracy_detected = points / (objects - missed).
struct CciResult {
  std::size_t objects = 0, correct = 0, close = 0, incorrect = 0, missed = 0, unlabeled = 0;
  double accuracy = 0.0, accuracy_detected = 0.0;
};
CciResult evaluate_cci(const CocoGroundTruth& gt, const std::vector<CocoDetection>& dets,
                       const SynonymSets* wordnet);

// numpy's pairwise summation (np.add.reduce of a contiguous float64 array).
double numpy_pairwise_sum(const double* a, std::size_t n);

}  // namespace anomnovic::component
