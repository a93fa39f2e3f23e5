// localize_command.cpp: `anomnovic-train localize`: choose the localization thresholds of a
// trained MAE by measurement (docs/localization.md, "Tuning").
//
// The MAE runs once per image of a validation set (an `anomnovic-train workspace --split test`
// directory: DIR/gt.json with file names relative to DIR); its outputs stay in memory. Then:
//  1. s_r candidates: percentiles (99, 99.5, 99.9) of the per-pixel error sum_c |Î_c - I_c| over
//     the pixels the MAE calls table (sigmoid > 0.5) that lie outside every GT box, i.e. the
//     error level of the normal table.
//  2. Coordinate descent (two passes, fields in a fixed order, each over a fixed grid) of the
//     Localizer's open parameters, maximising class-agnostic COCO AP + AP50 (`anomnovic eval
//     --class-agnostic`'s numbers) over the whole set. The paper's values (9x9 filter, merge
//     IoU 0.65, "multiple" = 2) stay fixed.
// With --shifts k / --zoom z the MAE's maps are those of its window ensemble (mae_shifts.hpp), and
// the written config carries mae_shifts / mae_zoom so that detect and the pipeline run the same.
// Writes the best LocalizeConfig as JSON (--out, normally <model>/localize.json) with the
// provenance under "_tuned_on", and every evaluated configuration with its AP to --report.
#include <CLI/CLI.hpp>
#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iterator>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/coco_eval.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/component/mae_shifts.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/training/commands.hpp"
#include "anomnovic/training/logistic_fit.hpp"
#include "anomnovic/training/tree_fit.hpp"

namespace anomnovic::training {

namespace fs = std::filesystem;
using component::CocoDetection;
using component::LocalizeConfig;

namespace {

struct Cached {
  std::int64_t id = 0;
  int width = 0, height = 0;
  std::vector<float> out, in;  // [5][S][S], [3][S][S]
};

struct Score {
  double ap = 0, ap50 = 0, objective = 0;
  std::size_t dets = 0;
};

// Class-agnostic COCO AP and AP50 of dets against gt (exactly `anomnovic eval --class-agnostic`).
Score coco_score(const component::CocoGroundTruth& gt, const std::vector<CocoDetection>& dets) {
  component::CocoEvalParams p;
  p.use_cats = false;
  const auto r = component::evaluate_coco(gt, dets, p);
  Score s;
  s.ap = std::max(0.0, r.stats[0]);
  s.ap50 = std::max(0.0, r.stats[1]);
  s.objective = s.ap + s.ap50;
  s.dets = dets.size();
  return s;
}

Score evaluate(const LocalizeConfig& lc, int size, const std::vector<Cached>& cache,
               const component::CocoGroundTruth& gt) {
  auto loc = component::Localizer::configure(lc, size, 100);
  if (!loc) return {-1, -1, -2, 0};
  std::vector<component::Box> boxes(100);
  std::vector<CocoDetection> dets;
  for (const Cached& c : cache) {
    const int n = loc->run(c.out.data(), c.in.data(), c.width, c.height, boxes.data());
    for (int i = 0; i < n; ++i) {
      const auto& b = boxes[static_cast<std::size_t>(i)];
      CocoDetection d;
      d.image_id = c.id;
      d.category_id = 1;
      d.bbox = {b.x, b.y, b.w, b.h};
      d.score = b.score;
      dets.push_back(d);
    }
  }
  return coco_score(gt, dets);
}

// Step 11's training data: every box of `lc` (its rescore off) on every image, with its features
// and a soft label, the fraction of the COCO IoU thresholds 0.50, 0.55, ..., 0.95 that its best
// IoU with a GT box of its image meets (AP averages over the same ten).
struct RescoreData {
  std::vector<CocoDetection> dets;
  std::vector<std::size_t> image;  // index into the cache
  std::vector<float> features;     // kRescoreFeatures per box
  std::vector<double> label;
};

// The GT box of `image` with the highest box IoU with b (the last of equals), and that IoU (0 and
// null without one).
struct GtMatch {
  double iou = 0.0;
  const std::array<double, 4>* box = nullptr;
};
GtMatch best_gt(const std::array<double, 4>& b, std::int64_t image,
                const component::CocoGroundTruth& gt) {
  GtMatch m;
  for (const auto& a : gt.annotations) {
    if (a.image_id != image) continue;
    const double v = component::coco_box_iou(b, a.bbox, a.iscrowd);
    if (v >= m.iou) m.iou = v, m.box = &a.bbox;
  }
  return m;
}

// The soft label of a box whose best GT IoU is `iou`: the fraction of the COCO IoU thresholds
// 0.50, 0.55, ..., 0.95 it meets (AP averages over the same ten).
double soft_label(double iou) {
  static const auto thresholds = component::coco_iou_thresholds();
  int met = 0;
  for (double t : thresholds) met += iou >= t;
  return met / static_cast<double>(thresholds.size());
}

RescoreData collect_rescore_data(LocalizeConfig lc, int size, const std::vector<Cached>& cache,
                                 const component::CocoGroundTruth& gt) {
  RescoreData d;
  lc.rescore = false;
  lc.variants.clear();
  const int cap = 2 * lc.max_components;  // every survivor: the features see the whole frame
  auto loc = component::Localizer::configure(lc, size, cap);
  if (!loc) return d;
  std::vector<component::Box> boxes(static_cast<std::size_t>(cap));
  float f[component::kRescoreFeatures];
  for (std::size_t k = 0; k < cache.size(); ++k) {
    const Cached& c = cache[k];
    const int n = loc->run(c.out.data(), c.in.data(), c.width, c.height, boxes.data());
    for (int i = 0; i < n; ++i) {
      const auto& b = boxes[static_cast<std::size_t>(i)];
      component::localize_detail::rescore_features(boxes.data(), n, i, static_cast<float>(c.width),
                                                   static_cast<float>(c.height), f);
      CocoDetection det;
      det.image_id = c.id;
      det.category_id = 1;
      det.bbox = {b.x, b.y, b.w, b.h};
      det.score = b.score;
      d.dets.push_back(det);
      d.image.push_back(k);
      d.features.insert(d.features.end(), f, f + component::kRescoreFeatures);
      d.label.push_back(soft_label(best_gt(det.bbox, c.id, gt).iou));
    }
  }
  return d;
}

// AP + AP50 of the boxes of the images with in_subset[image], scored by `fit` (or by their own
// step-9 scores when fit is null), against the same images' GT.
Score subset_score(const RescoreData& d, const std::vector<char>& in_subset,
                   const std::vector<Cached>& cache, const component::CocoGroundTruth& gt,
                   const LogisticFit* fit) {
  component::CocoGroundTruth sub;
  sub.categories = gt.categories;
  std::vector<std::int64_t> ids;
  for (std::size_t k = 0; k < cache.size(); ++k)
    if (in_subset[k]) ids.push_back(cache[k].id);
  for (const auto& im : gt.images)
    if (std::find(ids.begin(), ids.end(), im.id) != ids.end()) sub.images.push_back(im);
  for (const auto& a : gt.annotations)
    if (std::find(ids.begin(), ids.end(), a.image_id) != ids.end()) sub.annotations.push_back(a);
  std::vector<CocoDetection> dets;
  float w[component::kRescoreFeatures] = {};
  if (fit) {
    for (int j = 0; j < component::kRescoreFeatures; ++j) w[j] = static_cast<float>(fit->weight[j]);
  }
  for (std::size_t i = 0; i < d.dets.size(); ++i) {
    if (!in_subset[d.image[i]]) continue;
    CocoDetection det = d.dets[i];
    if (fit) {
      det.score = component::localize_detail::rescore_score(
          w, static_cast<float>(fit->bias), d.features.data() + i * component::kRescoreFeatures);
    }
    dets.push_back(det);
  }
  return coco_score(sub, dets);
}

// Fits the logistic model on the boxes of the images with in_subset[image].
LogisticFit fit_subset(const RescoreData& d, const std::vector<char>& in_subset, double l2) {
  std::vector<float> x;
  std::vector<double> y;
  for (std::size_t i = 0; i < d.label.size(); ++i) {
    if (!in_subset[d.image[i]]) continue;
    x.insert(
        x.end(), d.features.begin() + static_cast<std::ptrdiff_t>(i * component::kRescoreFeatures),
        d.features.begin() + static_cast<std::ptrdiff_t>((i + 1) * component::kRescoreFeatures));
    y.push_back(d.label[i]);
  }
  return fit_logistic(x, component::kRescoreFeatures, y, l2);
}

// A configuration's boxes with learned scores: `cv` scored by the fit on the other half of the
// images (for cross-validation); `fit_all` is the fit on every image (for the written file).
struct ScoredBoxes {
  const RescoreData* data = nullptr;
  std::vector<float> cv;
  LogisticFit fit_all;
  // Per image: the box indices in the order the Localizer emits them with the cv scores (stable
  // by score), at most 100 (its max_detections in the tuner).
  std::vector<std::vector<std::size_t>> emitted;
};

ScoredBoxes score_boxes(const RescoreData& d, const std::vector<char> fold[2], double l2) {
  ScoredBoxes sb;
  sb.data = &d;
  sb.cv.assign(d.dets.size(), 0.0f);
  for (int h = 0; h < 2; ++h) {
    const LogisticFit f = fit_subset(d, fold[1 - h], l2);
    float w[component::kRescoreFeatures];
    for (int j = 0; j < component::kRescoreFeatures; ++j) w[j] = static_cast<float>(f.weight[j]);
    for (std::size_t i = 0; i < d.dets.size(); ++i) {
      if (!fold[h][d.image[i]]) continue;
      sb.cv[i] = component::localize_detail::rescore_score(
          w, static_cast<float>(f.bias), d.features.data() + i * component::kRescoreFeatures);
    }
  }
  sb.fit_all = fit_subset(d, std::vector<char>(fold[0].size(), 1), l2);
  constexpr std::size_t kCap = 100;
  sb.emitted.resize(fold[0].size());
  for (std::size_t i = 0; i < d.dets.size(); ++i) sb.emitted[d.image[i]].push_back(i);
  for (auto& v : sb.emitted) {
    std::stable_sort(v.begin(), v.end(),
                     [&](std::size_t a, std::size_t b) { return sb.cv[a] > sb.cv[b]; });
    if (v.size() > kCap) v.resize(kCap);
  }
  return sb;
}

// One image's pool as the Localizer builds it in step 12: each member's emitted boxes with their
// cross-validation scores, in member order, with the member index, the box's step-11 features
// (kRescoreFeatures each) and its soft label.
struct Pool {
  std::vector<component::Box> boxes;
  std::vector<std::uint8_t> member;
  std::vector<float> features;
  std::vector<double> label;
};

void build_pool(const std::vector<const ScoredBoxes*>& members, std::size_t k, Pool* p) {
  p->boxes.clear(), p->member.clear(), p->features.clear(), p->label.clear();
  for (std::size_t m = 0; m < members.size(); ++m) {
    const RescoreData& d = *members[m]->data;
    for (std::size_t i : members[m]->emitted[k]) {
      const auto& bb = d.dets[i].bbox;
      component::Box b;
      b.x = static_cast<float>(bb[0]), b.y = static_cast<float>(bb[1]);
      b.w = static_cast<float>(bb[2]), b.h = static_cast<float>(bb[3]);
      b.score = members[m]->cv[i];
      p->boxes.push_back(b);
      p->member.push_back(static_cast<std::uint8_t>(m));
      const float* f = d.features.data() + i * component::kRescoreFeatures;
      p->features.insert(p->features.end(), f, f + component::kRescoreFeatures);
      p->label.push_back(d.label[i]);
    }
  }
}

// Step 12 as the Localizer runs it, on the cross-validation scores of `members` (the first is
// the configuration itself): per image, each member's emitted boxes, pooled in member order, the
// agreement term of pool_cfg applied (or, with pool_scores, the pooled boxes' scores replaced by
// (*pool_scores)[image], as a pool model does; with pool_boxes, their edges replaced by
// (*pool_boxes)[image], as the box refinement does) and deduplicated by localize_detail::pool_nms.
// Returns the mean over the two halves of the pooled boxes' AP + AP50.
double pooled_cv_objective(const std::vector<const ScoredBoxes*>& members,
                           const LocalizeConfig& pool_cfg, const std::vector<char> fold[2],
                           const std::vector<Cached>& cache, const component::CocoGroundTruth& gt,
                           const std::vector<std::vector<float>>* pool_scores = nullptr,
                           const std::vector<std::vector<component::Box>>* pool_boxes = nullptr) {
  constexpr int kCap = 100;
  double objective = 0.0;
  Pool p;
  std::vector<component::Box>& pool = p.boxes;
  std::vector<std::uint8_t>& member = p.member;
  for (int h = 0; h < 2; ++h) {
    RescoreData pooled;
    std::vector<char> all_of_h(cache.size(), 0);
    for (std::size_t k = 0; k < cache.size(); ++k) {
      if (!fold[h][k]) continue;
      all_of_h[k] = 1;
      build_pool(members, k, &p);
      if (pool_boxes) {
        for (std::size_t i = 0; i < pool.size(); ++i) {
          const component::Box& r = (*pool_boxes)[k][i];
          pool[i].x = r.x, pool[i].y = r.y, pool[i].w = r.w, pool[i].h = r.h;
        }
      }
      if (pool_scores) {
        for (std::size_t i = 0; i < pool.size(); ++i) pool[i].score = (*pool_scores)[k][i];
      } else if (pool_cfg.variant_support > 0.0f) {
        component::localize_detail::pool_support(
            pool.data(), member.data(), static_cast<int>(pool.size()),
            static_cast<int>(members.size()), pool_cfg.variant_support_iou,
            pool_cfg.variant_support);
      }
      const int n = component::localize_detail::pool_nms(pool.data(), static_cast<int>(pool.size()),
                                                         pool_cfg.variant_iou, kCap, 0.0f,
                                                         pool_cfg.variant_soft);
      for (int i = 0; i < n; ++i) {
        CocoDetection det;
        det.image_id = cache[k].id;
        det.category_id = 1;
        det.bbox = {pool[i].x, pool[i].y, pool[i].w, pool[i].h};
        det.score = pool[i].score;
        pooled.dets.push_back(det);
        pooled.image.push_back(k);
      }
    }
    objective += subset_score(pooled, all_of_h, cache, gt, nullptr).objective / 2;
  }
  return objective;
}

// Soft-NMS for the pool (variant_soft {0, 0.5, ..., 6} x variant_iou {0, ..., 0.7}; greedy NMS
// only from IoU 0.4) chosen on the pooled objective with the given pool scores and boxes: returns
// cfg with the best pair, *objective raised to its value (cfg's own pair stays unless a trial
// beats *objective).
LocalizeConfig choose_soft_nms(const std::vector<const ScoredBoxes*>& members, LocalizeConfig cfg,
                               const std::vector<char> fold[2], const std::vector<Cached>& cache,
                               const component::CocoGroundTruth& gt,
                               const std::vector<std::vector<float>>* pool_scores,
                               const std::vector<std::vector<component::Box>>* pool_boxes,
                               double* objective) {
  LocalizeConfig chosen = cfg;
  for (double p : {0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0}) {
    for (double iou : {0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.65, 0.7}) {
      if (p == 0.0 && iou < 0.4) continue;  // greedy NMS at low IoU loses neighbours
      cfg.variant_soft = float(p), cfg.variant_iou = float(iou);
      const double obj =
          pooled_cv_objective(members, cfg, fold, cache, gt, pool_scores, pool_boxes);
      if (obj > *objective + 1e-9) chosen = cfg, *objective = obj;
    }
  }
  return chosen;
}

// Boosted trees (steps 5 and 7) fitted on the per-image rows (k features each) and labels of
// the images with in[image].
runtime::Expected<component::PoolModel> fit_rows(const std::vector<std::vector<float>>& rows,
                                                 const std::vector<std::vector<double>>& labels,
                                                 const std::vector<char>& in, int k,
                                                 const TreeFitParams& params) {
  std::vector<float> x;
  std::vector<double> y;
  for (std::size_t i = 0; i < rows.size(); ++i) {
    if (!in[i]) continue;
    x.insert(x.end(), rows[i].begin(), rows[i].end());
    y.insert(y.end(), labels[i].begin(), labels[i].end());
  }
  return fit_trees(x, k, y, params);
}

// Step 5's trees: binary:logistic, `rounds` trees of `depth`, the other parameters the defaults.
TreeFitParams pool_tree_params(int rounds, int depth) {
  TreeFitParams params;
  params.rounds = rounds;
  params.max_depth = depth;
  return params;
}

// The pool model's score of each row of `rows` (k features each).
void score_rows(const component::PoolModel& m, const std::vector<float>& rows, int k,
                std::vector<float>* scores) {
  const std::size_t nk = static_cast<std::size_t>(k);
  scores->resize(rows.size() / nk);
  for (std::size_t i = 0; i < scores->size(); ++i)
    (*scores)[i] = component::localize_detail::pool_model_score(m, rows.data() + i * nk);
}

// The 2-fold cross-validated scores of every image's rows: the trees fitted on one half of the
// images (fit_rows) score the other half.
runtime::Expected<std::vector<std::vector<float>>> cv_scores(
    const std::vector<std::vector<float>>& rows, const std::vector<std::vector<double>>& labels,
    const std::vector<char> fold[2], int k, const TreeFitParams& params) {
  std::vector<std::vector<float>> scores(rows.size());
  for (int h = 0; h < 2; ++h) {
    auto m = fit_rows(rows, labels, fold[1 - h], k, params);
    if (!m) return m.error();
    for (std::size_t i = 0; i < rows.size(); ++i)
      if (fold[h][i]) score_rows(*m, rows[i], k, &scores[i]);
  }
  return scores;
}

// Step 6 (the box refinement): its sizes and tree parameters.
struct RefineSetup {
  int nf = 0;  // pool features per box
  int nr = 0;  // refine features per box (pool + edge)
  double min_iou = 0.3;
  TreeFitParams params;
};

// One refinement stage's data: per image, the pooled boxes as the stage sees them, their refine
// rows (the pool features, then edge_features() of the box) and edge targets (4 per box, the
// shifts onto the best GT box's edges, clamped to +-kMaxEdgeShift; NaN: best IoU under min_iou).
struct RefineStage {
  std::vector<std::vector<component::Box>> boxes;
  std::vector<std::vector<float>> rows, target;
  std::size_t trained = 0;
};

// A refine row's tail: edge_features() of b (frame pixels of c) on the maps of c, which loc's
// last run() read.
void box_edge_features(const component::Localizer& loc, const Cached& c, const component::Box& b,
                       float* out) {
  const int s = loc.map_size();
  component::localize_detail::edge_features(
      loc.context_tables().data(), static_cast<std::size_t>(s + 1) * (s + 1), s, b,
      static_cast<float>(c.width), static_cast<float>(c.height), 1.0f / loc.config().recon_scale,
      out);
}

RefineStage refine_stage(const std::vector<std::vector<component::Box>>& boxes,
                         const std::vector<std::vector<float>>& pool_rows, const RefineSetup& rs,
                         component::Localizer& loc, const std::vector<Cached>& cache,
                         const component::CocoGroundTruth& gt) {
  RefineStage st;
  st.boxes = boxes;
  st.rows.resize(cache.size());
  st.target.resize(cache.size());
  const std::size_t nf = static_cast<std::size_t>(rs.nf), nr = static_cast<std::size_t>(rs.nr);
  const double lim = component::kMaxEdgeShift;
  component::Box one;
  for (std::size_t k = 0; k < cache.size(); ++k) {
    const Cached& c = cache[k];
    loc.run(c.out.data(), c.in.data(), c.width, c.height, &one);  // the frame's tables
    const std::size_t n = boxes[k].size();
    st.rows[k].resize(n * nr);
    st.target[k].assign(n * 4, std::nanf(""));
    for (std::size_t i = 0; i < n; ++i) {
      float* row = st.rows[k].data() + i * nr;
      std::copy_n(pool_rows[k].data() + i * nf, nf, row);
      const component::Box& b = boxes[k][i];
      box_edge_features(loc, c, b, row + nf);
      const GtMatch match = best_gt({b.x, b.y, b.w, b.h}, c.id, gt);
      const std::array<double, 4>* g = match.box;
      if (!g || match.iou < rs.min_iou || b.w <= 0.0f || b.h <= 0.0f) continue;
      float* t = st.target[k].data() + i * 4;
      t[0] = static_cast<float>(std::clamp(((*g)[0] - b.x) / b.w, -lim, lim));
      t[1] = static_cast<float>(std::clamp(((*g)[1] - b.y) / b.h, -lim, lim));
      t[2] = static_cast<float>(std::clamp(((*g)[0] + (*g)[2] - b.x - b.w) / b.w, -lim, lim));
      t[3] = static_cast<float>(std::clamp(((*g)[1] + (*g)[3] - b.y - b.h) / b.h, -lim, lim));
      ++st.trained;
    }
  }
  return st;
}

using RefineEdges = std::array<component::PoolModel, 4>;

// The stage's four ensembles fitted on the training rows of the images with in[image].
runtime::Expected<RefineEdges> fit_refine(const RefineStage& st, const std::vector<char>& in,
                                          const RefineSetup& rs) {
  RefineEdges out;
  const std::size_t nr = static_cast<std::size_t>(rs.nr);
  for (std::size_t e = 0; e < 4; ++e) {
    std::vector<float> x;
    std::vector<double> y;
    for (std::size_t k = 0; k < st.boxes.size(); ++k) {
      if (!in[k]) continue;
      for (std::size_t i = 0; i < st.boxes[k].size(); ++i) {
        const float t = st.target[k][i * 4 + e];
        if (std::isnan(t)) continue;
        const auto row = st.rows[k].begin() + static_cast<std::ptrdiff_t>(i * nr);
        x.insert(x.end(), row, row + static_cast<std::ptrdiff_t>(nr));
        y.push_back(t);
      }
    }
    auto m = fit_trees(x, rs.nr, y, rs.params);
    if (!m) return m.error();
    out[e] = std::move(*m);
  }
  return out;
}

// Image k's boxes of the stage moved by the ensembles, as the Localizer moves them.
std::vector<component::Box> apply_refine(const RefineEdges& m, const RefineStage& st, std::size_t k,
                                         const RefineSetup& rs, const Cached& c) {
  std::vector<component::Box> moved = st.boxes[k];
  for (std::size_t i = 0; i < moved.size(); ++i) {
    const float* row = st.rows[k].data() + i * static_cast<std::size_t>(rs.nr);
    float shift[4];
    for (std::size_t e = 0; e < 4; ++e)
      shift[e] = component::localize_detail::tree_margin(m[e], row);
    component::localize_detail::shift_edges(shift, static_cast<float>(c.width),
                                            static_cast<float>(c.height), &moved[i]);
  }
  return moved;
}

// Step 6's rows for the pool trees on the moved boxes: per image, each pooled box's
// pool_model_feature_count(members, true) features (its pool features, the edge features of its
// moved box moved[k][i] and the shifts from the pooled box to it) and the moved box's soft label.
void moved_pool_rows(const std::vector<const ScoredBoxes*>& members,
                     const std::vector<std::vector<component::Box>>& moved,
                     const std::vector<std::vector<float>>& pool_rows, int nf,
                     component::Localizer& loc, const std::vector<Cached>& cache,
                     const component::CocoGroundTruth& gt, std::vector<std::vector<float>>* rows,
                     std::vector<std::vector<double>>* labels) {
  const int nm = static_cast<int>(members.size());
  const std::size_t nx = static_cast<std::size_t>(component::pool_model_feature_count(nm, true));
  rows->assign(cache.size(), {});
  labels->assign(cache.size(), {});
  Pool pl;
  component::Box one;
  for (std::size_t k = 0; k < cache.size(); ++k) {
    const Cached& c = cache[k];
    loc.run(c.out.data(), c.in.data(), c.width, c.height, &one);  // the frame's tables
    build_pool(members, k, &pl);
    const std::size_t n = pl.boxes.size();
    (*rows)[k].resize(n * nx);
    for (std::size_t i = 0; i < n; ++i) {
      float* row = (*rows)[k].data() + i * nx;
      std::copy_n(pool_rows[k].data() + i * static_cast<std::size_t>(nf), nf, row);
      const component::Box& b = moved[k][i];
      box_edge_features(loc, c, b, row + nf);
      component::localize_detail::moved_shifts(pl.boxes[i], b, row + nf + component::kEdgeFeatures);
      (*labels)[k].push_back(soft_label(best_gt({b.x, b.y, b.w, b.h}, c.id, gt).iou));
    }
  }
}

}  // namespace

int localize_main(int argc, char** argv) {
  CLI::App app{"Tune the localization thresholds of a trained MAE on a validation set", "localize"};
  std::string mae_dir, set_dir, out, report, init;
  int passes = 2;
  int shifts = 1;
  double zoom = 1.0;
  bool rescore = true;
  double rescore_l2 = 1.0;
  int max_variants = 8;
  double variant_min_gain = 0.003;
  bool pool_model = true, pool_force = false;
  std::vector<int> pool_depths = {4, 6};
  int pool_rounds = TreeFitParams{}.rounds;
  int refine_stages = 1, refine_rounds = 300, refine_depth = 6;
  double refine_eta = 0.05;
  bool refine_force = false;
  double refine_min_iou = 0.3;
  int rank_rounds = 300, rank_depth = 4;
  double rank_eta = 0.05;
  bool rank_force = false;
  component::RuntimeOptions rt_opts;
  app.add_option("--mae", mae_dir, "MAE model directory")->required();
  app.add_option("--set", set_dir,
                 "validation set: an `anomnovic-train workspace --split test` directory")
      ->required();
  app.add_option("--out", out, "output LocalizeConfig JSON (e.g. <model>/localize.json)")
      ->required();
  app.add_option("--report", report, "every evaluated configuration with its AP (JSON)");
  app.add_option("--passes", passes, "coordinate-descent passes")->capture_default_str();
  app.add_option("--shifts", shifts,
                 "MAE shift ensemble per axis (1: off; k: k^2 copies shifted by patch/k)")
      ->capture_default_str();
  app.add_option("--zoom", zoom,
                 "MAE map zoom: the frame at round(S * zoom)^2, covered by overlapping windows")
      ->capture_default_str();
  app.add_option("--init", init,
                 "start from this LocalizeConfig JSON (its rescore is refitted; its mae_shifts / "
                 "mae_zoom are the defaults of --shifts / --zoom); with --passes 0 only the "
                 "learned score is fitted");
  app.add_flag("--rescore,!--no-rescore", rescore,
               "fit the learned box score (LocalizeConfig::rescore) after the thresholds; kept "
               "only if it raises AP + AP50 in 2-fold cross-validation over the images")
      ->capture_default_str();
  app.add_option("--rescore-l2", rescore_l2, "L2 penalty of the score's logistic fit")
      ->capture_default_str();
  app.add_option("--variants", max_variants,
                 "at most this many variant configurations (LocalizeConfig::variants, step 12), "
                 "chosen greedily by 2-fold cross-validated AP + AP50 of the pooled boxes; 0: "
                 "none (needs the learned score)")
      ->capture_default_str()
      ->check(CLI::Range(0, 16));
  app.add_option("--variant-min-gain", variant_min_gain,
                 "add a variant only if it raises the cross-validated AP + AP50 by more than this")
      ->capture_default_str();
  app.add_flag("--pool-model,!--no-pool-model", pool_model,
               "fit the learned pool score (LocalizeConfig::pool_model, boosted trees) after the "
               "variants; kept only if it raises the pooled cross-validated AP + AP50")
      ->capture_default_str();
  app.add_flag("--pool-force", pool_force,
               "keep the pool model even where the cross-validation prefers the agreement term "
               "(small sets, tests)");
  app.add_option("--pool-depths", pool_depths,
                 "tree depths the pool model's cross-validation chooses from")
      ->capture_default_str()
      ->check(CLI::Range(1, 12));
  app.add_option("--pool-rounds", pool_rounds, "trees in the pool model")
      ->capture_default_str()
      ->check(CLI::Range(1, 5000));
  app.add_option("--refine-stages", refine_stages,
                 "at most this many stages of the learned box refinement (LocalizeConfig::"
                 "refine_model, regression trees over the pool and edge features) after the pool "
                 "model, each kept only if it raises the pooled cross-validated AP + AP50; 0: none")
      ->capture_default_str()
      ->check(CLI::Range(0, 4));
  app.add_flag("--refine-force", refine_force,
               "keep the first refinement stage even where the cross-validation does not prefer "
               "it (small sets, tests)");
  app.add_option("--refine-rounds", refine_rounds, "trees per edge in the box refinement")
      ->capture_default_str()
      ->check(CLI::Range(1, 5000));
  app.add_option("--refine-eta", refine_eta, "learning rate of the box refinement's trees")
      ->capture_default_str()
      ->check(CLI::Range(0.001, 1.0));
  app.add_option("--refine-depth", refine_depth, "tree depth of the box refinement")
      ->capture_default_str()
      ->check(CLI::Range(1, 12));
  app.add_option("--refine-min-iou", refine_min_iou,
                 "the box refinement learns from the pooled boxes whose best IoU with a GT box "
                 "is at least this")
      ->capture_default_str()
      ->check(CLI::Range(0.05, 0.95));
  app.add_option("--rank-rounds", rank_rounds,
                 "trees of the learned ranking (LocalizeConfig::rank_model: boosted trees over "
                 "how the other pooled boxes and their pool-model scores sit around a box) after "
                 "the refinement, kept only if it raises the pooled cross-validated AP + AP50; 0: "
                 "none")
      ->capture_default_str()
      ->check(CLI::Range(0, 5000));
  app.add_option("--rank-depth", rank_depth, "tree depth of the learned ranking")
      ->capture_default_str()
      ->check(CLI::Range(1, 12));
  app.add_option("--rank-eta", rank_eta, "learning rate of the learned ranking's trees")
      ->capture_default_str()
      ->check(CLI::Range(0.001, 1.0));
  app.add_flag("--rank-force", rank_force,
               "keep the learned ranking even where the cross-validation does not prefer it "
               "(small sets, tests)");
  component::add_runtime_options(&app, &rt_opts);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e) == 0 ? 0 : 2;
  }
  const char* tag = "anomnovic-train localize";
  LocalizeConfig start;
  if (!init.empty()) {
    auto lc = component::load_localize_config(init);
    if (!lc) {
      std::fprintf(stderr, "%s: --init: %s\n", tag, lc.error().message.c_str());
      return 2;
    }
    start = *lc;
    start.rescore = false;
    start.variants.clear();  // chosen again in step 4, from the default pool NMS threshold
    start.variant_iou = LocalizeConfig{}.variant_iou;
    start.variant_support = LocalizeConfig{}.variant_support;
    start.variant_support_iou = LocalizeConfig{}.variant_support_iou;
    start.variant_soft = LocalizeConfig{}.variant_soft;
    start.pool_model = {};
    start.refine_model.clear();
    start.rank_model = {};
    if (app.count("--shifts") == 0) shifts = start.mae_shifts;
    if (app.count("--zoom") == 0) zoom = start.mae_zoom;
  }
  auto rt = component::resolve_runtime(rt_opts);
  if (!rt) {
    std::fprintf(stderr, "%s: %s\n", tag, rt.error().message.c_str());
    return 2;
  }
  runtime::MaeOptions mo;
  mo.isa = rt->isa;
  mo.placement = rt->placement;
  auto model = component::load_mae_with_shifts(mae_dir, *rt->pool, mo, shifts, zoom);
  if (!model) {
    std::fprintf(stderr, "%s: --mae %s: %s\n", tag, mae_dir.c_str(), model.error().message.c_str());
    return 1;
  }
  component::MaeShifts& ens = model->shifts;
  const runtime::MaeConfig& cfg = model->model->config();
  const std::string gt_path = (fs::path(set_dir) / "gt.json").string();
  auto gt = component::load_coco_gt(gt_path);
  if (!gt) {
    std::fprintf(stderr, "%s: %s\n", tag, gt.error().message.c_str());
    return 1;
  }
  const int s = ens.map_size();  // the maps the Localizer sees
  const std::size_t plane = static_cast<std::size_t>(s) * s;
  std::vector<float> map_in(3 * plane);

  // 1. The MAE once per image.
  std::vector<Cached> cache;
  std::vector<double> normal_err;
  const auto t0 = std::chrono::steady_clock::now();
  for (std::size_t k = 0; k < gt->images.size(); ++k) {
    const auto& im = gt->images[k];
    const std::string path = (fs::path(set_dir) / im.file_name).string();
    auto img = component::read_rgb(path);
    if (!img) {
      std::fprintf(stderr, "%s: %s\n", tag, img.error().message.c_str());
      return 1;
    }
    component::to_normalized_chw(*img, s, cfg.input_mean, cfg.input_std, map_in.data());
    ens.run(*model->model, map_in.data());
    Cached c;
    c.id = im.id, c.width = img->width, c.height = img->height;
    c.out.assign(ens.output(), ens.output() + 5 * plane);
    c.in = map_in;
    // Normal-table error samples: table prob > 0.5, outside every GT box (in map pixels).
    std::vector<std::uint8_t> inside(plane, 0);
    for (const auto& a : gt->annotations) {
      if (a.image_id != im.id) continue;
      const int x0 = std::max(0, int(a.bbox[0] * s / c.width) - 1);
      const int y0 = std::max(0, int(a.bbox[1] * s / c.height) - 1);
      const int x1 = std::min(s, int((a.bbox[0] + a.bbox[2]) * s / c.width) + 2);
      const int y1 = std::min(s, int((a.bbox[1] + a.bbox[3]) * s / c.height) + 2);
      for (int y = y0; y < y1; ++y)
        for (int x = x0; x < x1; ++x) inside[static_cast<std::size_t>(y) * s + x] = 1;
    }
    for (std::size_t p = 0; p < plane; p += 3) {                // every third pixel is plenty
      if (inside[p] || c.out[3 * plane + p] <= 0.0f) continue;  // logit > 0 <=> sigmoid > 0.5
      double e = 0;
      for (int ch = 0; ch < 3; ++ch) e += std::abs(c.out[ch * plane + p] - c.in[ch * plane + p]);
      normal_err.push_back(e);
    }
    cache.push_back(std::move(c));
    std::fprintf(stderr, "\r%s: MAE %zu/%zu", tag, k + 1, gt->images.size());
  }
  const double mae_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::fprintf(stderr, "  (%.1f s)\n", mae_s);
  if (normal_err.empty()) {
    std::fprintf(stderr, "%s: the MAE finds no table pixel outside the GT boxes\n", tag);
    return 1;
  }
  std::sort(normal_err.begin(), normal_err.end());
  auto pct = [&](double q) {
    return normal_err[std::min(normal_err.size() - 1,
                               static_cast<std::size_t>(q / 100.0 * normal_err.size()))];
  };
  const std::vector<double> scales = {pct(99.0), pct(99.5), pct(99.9)};
  std::fprintf(stderr, "%s: normal-table error percentiles 99 / 99.5 / 99.9: %.3f %.3f %.3f\n", tag,
               scales[0], scales[1], scales[2]);

  // 2. Coordinate descent.
  LocalizeConfig best = start;
  if (init.empty()) best.recon_scale = static_cast<float>(scales[1]);
  best.mae_shifts = shifts;
  best.mae_zoom = static_cast<float>(zoom);
  nlohmann::json evals = nlohmann::json::array();
  auto record = [&](const LocalizeConfig& lc, const Score& sc) {
    evals.push_back({{"config", nlohmann::json::parse(component::localize_config_to_json(lc))},
                     {"AP", sc.ap},
                     {"AP50", sc.ap50},
                     {"detections", sc.dets}});
  };
  if (auto l = component::Localizer::configure(best, s, 100); !l) {
    // (evaluate() scores a configuration the Localizer rejects as -1: the start must be valid)
    std::fprintf(stderr, "%s: the starting configuration: %s\n", tag, l.error().message.c_str());
    return 1;
  }
  Score best_score = evaluate(best, s, cache, *gt);
  record(best, best_score);
  std::fprintf(stderr, "%s: start AP %.4f AP50 %.4f\n", tag, best_score.ap, best_score.ap50);
  struct Axis {
    const char* name;
    std::vector<double> values;
    std::function<void(LocalizeConfig&, double)> set;
  };
  const std::vector<Axis> axes = {
      {"table_threshold",
       {0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9},
       [](LocalizeConfig& c, double v) { c.table_threshold = float(v); }},
      {"anomaly_threshold",
       {0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95},
       [](LocalizeConfig& c, double v) { c.anomaly_threshold = float(v); }},
      {"recon_scale", scales, [](LocalizeConfig& c, double v) { c.recon_scale = float(v); }},
      {"recon_threshold",
       {0.3, 0.5, 0.7, 0.9, 0.99},
       [](LocalizeConfig& c, double v) { c.recon_threshold = float(v); }},
      {"connectivity", {4, 8}, [](LocalizeConfig& c, double v) { c.connectivity = int(v); }},
      {"min_area",
       {2, 4, 8, 16, 32, 64, 128},
       [](LocalizeConfig& c, double v) { c.min_area = int(v); }},
      {"multi_intersect_frac",
       {0.3, 0.5, 0.7, 0.9},
       [](LocalizeConfig& c, double v) { c.multi_intersect_frac = float(v); }},
      {"score_floor",
       {0.0, 0.05, 0.1, 0.3, 0.5, 0.7, 1.0},
       [](LocalizeConfig& c, double v) { c.score_floor = float(v); }},
      {"use_mask_iou", {0, 1}, [](LocalizeConfig& c, double v) { c.use_mask_iou = v != 0; }},
      {"score_mix",
       {0.0, 0.25, 0.5, 0.75},
       [](LocalizeConfig& c, double v) { c.score_mix = float(v); }},
      {"split_depth",
       {0, 2, 3, 4, 6, 8, 12},
       [](LocalizeConfig& c, double v) { c.split_depth = int(v); }},
      {"split_rise", {0, 1, 2, 4}, [](LocalizeConfig& c, double v) { c.split_rise = int(v); }},
  };
  for (int pass = 0; pass < passes; ++pass) {
    bool changed = false;
    for (const Axis& ax : axes) {
      for (double v : ax.values) {
        LocalizeConfig trial = best;
        ax.set(trial, v);
        const Score sc = evaluate(trial, s, cache, *gt);
        record(trial, sc);
        if (sc.objective > best_score.objective + 1e-9) {
          best = trial, best_score = sc, changed = true;
        }
      }
      std::fprintf(stderr, "%s: pass %d %-22s -> AP %.4f AP50 %.4f\n", tag, pass + 1, ax.name,
                   best_score.ap, best_score.ap50);
    }
    if (!changed) break;
  }

  // 3. The learned score (step 11): a logistic model of each box's quality from its features,
  // fitted on the boxes of the tuned configuration. Kept only if, fitted on one half of the
  // images (even / odd index) and scored on the other, it beats the step-9 scores in AP + AP50
  // averaged over the two halves; then refitted on all images.
  nlohmann::ordered_json rescore_info = nullptr;
  std::vector<char> fold[2];
  for (int h = 0; h < 2; ++h) {
    fold[h].resize(cache.size());
    for (std::size_t k = 0; k < cache.size(); ++k)
      fold[h][k] = (k % 2) == static_cast<std::size_t>(h);
  }
  RescoreData base_data;  // step 3's boxes of the tuned configuration, reused by step 4
  if (rescore) {
    // Mean over the two halves of AP + AP50: step-9 scores (before) and learned (after).
    auto cross_validate = [&](const RescoreData& d, double* before, double* after) {
      *before = *after = 0.0;
      for (int h = 0; h < 2; ++h) {
        const LogisticFit f = fit_subset(d, fold[1 - h], rescore_l2);
        *before += subset_score(d, fold[h], cache, *gt, nullptr).objective / 2;
        *after += subset_score(d, fold[h], cache, *gt, &f).objective / 2;
      }
    };
    base_data = collect_rescore_data(best, s, cache, *gt);
    const RescoreData& d = base_data;
    double before = 0.0, after = 0.0;
    cross_validate(d, &before, &after);
    const std::vector<char> all(cache.size(), 1);
    const LogisticFit f = fit_subset(d, all, rescore_l2);
    const bool keep = after > before + 1e-9 && f.converged;
    std::fprintf(stderr,
                 "%s: rescore: %zu boxes, 2-fold AP + AP50 %.4f -> %.4f, fit %s in %d steps: %s\n",
                 tag, d.label.size(), before, after, f.converged ? "converged" : "NOT converged",
                 f.iterations, keep ? "kept" : "not kept");
    if (keep) {
      best.rescore = true;
      best.rescore_bias = static_cast<float>(f.bias);
      for (int j = 0; j < component::kRescoreFeatures; ++j)
        best.rescore_weight[j] = static_cast<float>(f.weight[j]);
      const Score sc = evaluate(best, s, cache, *gt);
      record(best, sc);
      std::fprintf(stderr, "%s: rescore on the whole set (fitted on it)  -> AP %.4f AP50 %.4f\n",
                   tag, sc.ap, sc.ap50);
      best_score = sc;
    }
    rescore_info = {{"boxes", d.label.size()},
                    {"l2", rescore_l2},
                    {"cv_objective_before", before},
                    {"cv_objective_after", after},
                    {"kept", keep}};
  }

  // 4. Variants (step 12): candidates are the tuned configuration with one field changed, each
  // with its own learned score. Greedy forward selection: add the candidate that raises the
  // pooled boxes' cross-validated AP + AP50 most, while it does.
  nlohmann::ordered_json variants_info = nullptr;
  nlohmann::ordered_json pool_info = nullptr;
  nlohmann::ordered_json refine_info = nullptr;
  nlohmann::ordered_json rank_info = nullptr;
  if (best.rescore && max_variants > 0) {
    struct Candidate {
      std::string name;
      LocalizeConfig cfg;
    };
    std::vector<Candidate> cands;
    struct VariantAxis {
      const char* name;
      std::vector<double> values;
      double current;
      void (*set)(LocalizeConfig&, double);
    };
    const VariantAxis vaxes[] = {
        {"anomaly_threshold",
         {0.5, 0.6, 0.8, 0.9},
         best.anomaly_threshold,
         [](LocalizeConfig& c, double x) { c.anomaly_threshold = float(x); }},
        {"table_threshold",
         {0.5, 0.9},
         best.table_threshold,
         [](LocalizeConfig& c, double x) { c.table_threshold = float(x); }},
        {"recon_threshold",
         {0.3, 0.9},
         best.recon_threshold,
         [](LocalizeConfig& c, double x) { c.recon_threshold = float(x); }},
        {"split_depth",
         {0, 4, 12},
         double(best.split_depth),
         [](LocalizeConfig& c, double x) { c.split_depth = int(x); }},
        {"min_area",
         {8, 128},
         double(best.min_area),
         [](LocalizeConfig& c, double x) { c.min_area = int(x); }},
    };
    constexpr std::size_t kPairAxes = 4;  // pairs of changes among the first four axes
    const std::size_t na = std::size(vaxes);
    for (std::size_t a = 0; a < na; ++a) {
      for (double v : vaxes[a].values) {
        if (v == vaxes[a].current) continue;
        LocalizeConfig c = best;
        vaxes[a].set(c, v);
        char buf[96];
        std::snprintf(buf, sizeof(buf), "%s=%g", vaxes[a].name, v);
        cands.push_back({buf, c});
      }
    }
    for (std::size_t a = 0; a < kPairAxes; ++a) {
      for (std::size_t b = a + 1; b < kPairAxes; ++b) {
        for (double v : vaxes[a].values) {
          for (double w : vaxes[b].values) {
            if (v == vaxes[a].current || w == vaxes[b].current) continue;
            LocalizeConfig c = best;
            vaxes[a].set(c, v);
            vaxes[b].set(c, w);
            char buf[96];
            std::snprintf(buf, sizeof(buf), "%s=%g,%s=%g", vaxes[a].name, v, vaxes[b].name, w);
            cands.push_back({buf, c});
          }
        }
      }
    }
    std::vector<RescoreData> data;  // the candidates' (scored[c + 1] points into data[c])
    data.reserve(cands.size());
    std::vector<ScoredBoxes> scored;
    scored.reserve(cands.size() + 1);
    scored.push_back(score_boxes(base_data, fold, rescore_l2));
    for (const Candidate& c : cands) {
      data.push_back(collect_rescore_data(c.cfg, s, cache, *gt));
      scored.push_back(score_boxes(data.back(), fold, rescore_l2));
    }
    std::vector<const ScoredBoxes*> members = {&scored[0]};
    const double alone = pooled_cv_objective(members, best, fold, cache, *gt);
    double current = alone;
    std::vector<std::size_t> chosen;
    // The pool's own fields (variant_iou, the agreement term): a trial of them replaces best
    // when it raises the pooled objective.
    auto adopt_if_better = [&](const LocalizeConfig& trial) {
      const double obj = pooled_cv_objective(members, trial, fold, cache, *gt);
      if (obj > current + 1e-9) best = trial, current = obj;
    };
    std::fprintf(stderr, "%s: variants: %zu candidates, pooled 2-fold AP + AP50 %.4f alone\n", tag,
                 cands.size(), alone);
    // Greedy growth: adds the best candidate while it raises the pooled objective by more than
    // variant_min_gain, re-choosing the pool's NMS threshold after each (from the soft-NMS range
    // once soft-NMS is on).
    auto grow = [&] {
      while (static_cast<int>(chosen.size()) < max_variants) {
        std::size_t pick = cands.size();
        double pick_obj = current + variant_min_gain;  // each variant costs a Localizer pass
        for (std::size_t c = 0; c < cands.size(); ++c) {
          if (std::find(chosen.begin(), chosen.end(), c) != chosen.end()) continue;
          if (!scored[c + 1].fit_all.converged) continue;
          members.push_back(&scored[c + 1]);
          const double obj = pooled_cv_objective(members, best, fold, cache, *gt);
          members.pop_back();
          if (obj > pick_obj) pick = c, pick_obj = obj;
        }
        if (pick == cands.size()) break;
        chosen.push_back(pick);
        members.push_back(&scored[pick + 1]);
        current = pick_obj;
        const std::vector<double> ious =
            best.variant_soft > 0.0f ? std::vector<double>{0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6}
                                     : std::vector<double>{0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75};
        for (double iou : ious) {
          LocalizeConfig trial = best;
          trial.variant_iou = float(iou);
          adopt_if_better(trial);
        }
        std::fprintf(stderr,
                     "%s: variants: + %-40s -> pooled 2-fold AP + AP50 %.4f (variant_iou %g)\n",
                     tag, cands[pick].name.c_str(), current, best.variant_iou);
      }
    };
    grow();
    // The agreement term: each weight at each IoU, adopted where it raises the objective.
    auto sweep_agreement = [&](std::initializer_list<double> weights) {
      for (double si : {0.5, 0.6, 0.7, 0.8}) {
        for (double sw : weights) {
          LocalizeConfig trial = best;
          trial.variant_support = float(sw), trial.variant_support_iou = float(si);
          adopt_if_better(trial);
        }
      }
    };
    const double before_support = current;
    if (!chosen.empty()) {
      sweep_agreement({0.5, 1.0, 2.0, 3.0, 4.0});
      std::fprintf(stderr,
                   "%s: variants: agreement weight %g at IoU %g -> pooled 2-fold AP + AP50 %.4f\n",
                   tag, best.variant_support, best.variant_support_iou, current);
    }
    // Soft-NMS for the pool, with its IoU threshold (the agreement term is then chosen again).
    const double before_soft = current;
    if (!chosen.empty()) {
      for (double p : {0.5, 1.0, 2.0, 3.0, 4.0, 6.0}) {
        for (double iou : {0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6}) {
          LocalizeConfig trial = best;
          trial.variant_soft = float(p), trial.variant_iou = float(iou);
          adopt_if_better(trial);
        }
      }
      if (best.variant_soft > 0.0f) sweep_agreement({0.0, 0.5, 1.0, 2.0, 3.0, 4.0});
      std::fprintf(stderr,
                   "%s: variants: soft-NMS power %g at IoU %g, agreement weight %g at IoU %g -> "
                   "pooled 2-fold AP + AP50 %.4f\n",
                   tag, best.variant_soft, best.variant_iou, best.variant_support,
                   best.variant_support_iou, current);
    }
    // Under soft-NMS further variants can pay (their alternatives are kept, ranked low): grow
    // the pool again.
    const std::size_t before_regrow = chosen.size();
    if (best.variant_soft > 0.0f) grow();
    // 5. The learned pool score (LocalizeConfig::pool_model): boosted trees over every pooled
    // box's pool_features(), built from the members' cross-validation scores (stacking: the
    // trees see the scores a box gets on images its member's score was not fitted on). Fitted on
    // one half of the images and scored on the other (each tree depth of --pool-depths); kept
    // if it beats the agreement term's pooled objective, then soft-NMS is chosen again and the
    // trees are refitted on all images.
    if (pool_model && !chosen.empty()) {
      const int nm = static_cast<int>(members.size());
      const int nf = component::pool_feature_count(nm);
      std::vector<std::vector<float>> rows(cache.size());
      std::vector<std::vector<double>> labels(cache.size());
      std::vector<float> fscratch;
      Pool pl;
      std::size_t total = 0;
      for (std::size_t k = 0; k < cache.size(); ++k) {
        build_pool(members, k, &pl);
        const int n = static_cast<int>(pl.boxes.size());
        rows[k].resize(static_cast<std::size_t>(n) * nf);
        component::localize_detail::pool_features(
            pl.boxes.data(), pl.member.data(), pl.features.data(), n, nm,
            static_cast<float>(cache[k].width), static_cast<float>(cache[k].height),
            rows[k].data());
        labels[k] = pl.label;
        total += pl.label.size();
      }
      LocalizeConfig trial = best;
      trial.variant_support = 0.0f;
      double pick_obj = -1.0;
      int pick_depth = 0;
      std::vector<std::vector<float>> pick_scores;
      const auto tp = std::chrono::steady_clock::now();
      for (int depth : pool_depths) {
        auto scores = cv_scores(rows, labels, fold, nf, pool_tree_params(pool_rounds, depth));
        if (!scores) {
          std::fprintf(stderr, "%s: pool model: %s\n", tag, scores.error().message.c_str());
          return 1;
        }
        const double obj = pooled_cv_objective(members, trial, fold, cache, *gt, &*scores);
        std::fprintf(stderr, "%s: pool model: depth %d, %d trees -> pooled 2-fold AP + AP50 %.4f\n",
                     tag, depth, pool_rounds, obj);
        if (obj > pick_obj) pick_obj = obj, pick_depth = depth, pick_scores = std::move(*scores);
      }
      const double before_pool = current;
      const bool keep = pool_force || pick_obj > current + 1e-9;
      if (keep) {
        current = pick_obj;
        trial = choose_soft_nms(members, trial, fold, cache, *gt, &pick_scores, nullptr, &current);
        auto m = fit_rows(rows, labels, std::vector<char>(cache.size(), 1), nf,
                          pool_tree_params(pool_rounds, pick_depth));
        if (!m) {
          std::fprintf(stderr, "%s: pool model: %s\n", tag, m.error().message.c_str());
          return 1;
        }
        best = trial;
        best.pool_model = std::move(*m);
      }
      // What step 7 ranks: the pooled boxes (moved, with a kept refinement), the pool model's
      // cross-validated scores of them and their soft labels.
      std::vector<std::vector<float>> stage_scores;
      std::vector<std::vector<double>> stage_labels = labels;
      std::vector<std::vector<component::Box>> stage_boxes(cache.size());
      if (keep) {
        stage_scores = pick_scores;
        for (std::size_t k = 0; k < cache.size(); ++k) {
          build_pool(members, k, &pl);
          stage_boxes[k] = pl.boxes;
        }
      }
      // 6. The learned box refinement (LocalizeConfig::refine_model), stage after stage (at most
      // --refine-stages): per edge, regression trees from each pooled box's pool features and
      // edge_features() to the shift that would move that edge onto its best GT box's (boxes
      // with best IoU >= --refine-min-iou), fitted on one half of the images and applied on the
      // other under the pool model's cross-validated scores. A stage is kept if that raises the
      // pooled objective; the next stage learns from the boxes the stage moved (on the images
      // its trees did not see). Then soft-NMS is chosen again on the moved boxes. Each stage's
      // file trees are fitted on all images.
      if (keep && refine_stages > 0) {
        const auto tr = std::chrono::steady_clock::now();
        RefineSetup rs;
        rs.nf = nf;
        rs.nr = component::refine_feature_count(nm);
        rs.min_iou = refine_min_iou;
        rs.params.objective = TreeObjective::kSquaredError;
        rs.params.rounds = refine_rounds;
        rs.params.max_depth = refine_depth;
        rs.params.eta = refine_eta;
        LocalizeConfig plain = best;  // the configuration alone: its maps' summed-area tables
        plain.variants.clear();
        plain.pool_model = {};
        auto loc = component::Localizer::configure(plain, s, 1);
        if (!loc) {
          std::fprintf(stderr, "%s: refine: %s\n", tag, loc.error().message.c_str());
          return 1;
        }
        std::vector<std::vector<component::Box>> cur = stage_boxes;  // the boxes as pooled
        const double before_refine = current;
        double stage_obj = current;
        nlohmann::ordered_json stages = nlohmann::ordered_json::array();
        std::vector<component::PoolModel> kept_models;
        for (int stage = 0; stage < refine_stages; ++stage) {
          const RefineStage st = refine_stage(cur, rows, rs, *loc, cache, *gt);
          std::vector<std::vector<component::Box>> moved(cache.size());
          for (int h = 0; h < 2; ++h) {
            auto m = fit_refine(st, fold[1 - h], rs);
            if (!m) {
              std::fprintf(stderr, "%s: refine: %s\n", tag, m.error().message.c_str());
              return 1;
            }
            for (std::size_t k = 0; k < cache.size(); ++k)
              if (fold[h][k]) moved[k] = apply_refine(*m, st, k, rs, cache[k]);
          }
          const double obj =
              pooled_cv_objective(members, best, fold, cache, *gt, &pick_scores, &moved);
          const bool better = obj > stage_obj + 1e-9 || (refine_force && stage == 0);
          std::fprintf(stderr,
                       "%s: refine: stage %d, %zu boxes to learn from -> pooled 2-fold AP + AP50 "
                       "%.4f: %s\n",
                       tag, stage + 1, st.trained, obj, better ? "kept" : "not kept");
          stages.push_back({{"boxes", st.trained}, {"cv_objective", obj}, {"kept", better}});
          if (!better) break;
          stage_obj = obj;
          auto m = fit_refine(st, std::vector<char>(cache.size(), 1), rs);
          if (!m) {
            std::fprintf(stderr, "%s: refine: %s\n", tag, m.error().message.c_str());
            return 1;
          }
          for (auto& e : *m) kept_models.push_back(std::move(e));
          cur = std::move(moved);
        }
        // The pool trees again, now scoring the moved boxes (rows extended by the moved box's
        // edge features and shifts, labels of the moved boxes), as the Localizer does with a
        // refinement; the refinement is kept if that beats the pool without it.
        double moved_obj = -1.0;
        bool keep_refine = false;
        if (!kept_models.empty()) {
          std::vector<std::vector<float>> xrows;
          std::vector<std::vector<double>> xlabels;
          moved_pool_rows(members, cur, rows, nf, *loc, cache, *gt, &xrows, &xlabels);
          const int nx = component::pool_model_feature_count(nm, true);
          const TreeFitParams xp = pool_tree_params(pool_rounds, pick_depth);
          auto cv = cv_scores(xrows, xlabels, fold, nx, xp);
          if (!cv) {
            std::fprintf(stderr, "%s: refine: %s\n", tag, cv.error().message.c_str());
            return 1;
          }
          std::vector<std::vector<float>>& xs = *cv;
          moved_obj = pooled_cv_objective(members, best, fold, cache, *gt, &xs, &cur);
          keep_refine = moved_obj > before_refine + 1e-9 || refine_force;
          std::fprintf(stderr,
                       "%s: refine: %zu stage(s), the pool trees on the moved boxes -> pooled "
                       "2-fold AP + AP50 %.4f: %s\n",
                       tag, kept_models.size() / 4, moved_obj, keep_refine ? "kept" : "not kept");
          if (keep_refine) {
            current = moved_obj;
            const LocalizeConfig t3 =
                choose_soft_nms(members, best, fold, cache, *gt, &xs, &cur, &current);
            auto m = fit_rows(xrows, xlabels, std::vector<char>(cache.size(), 1), nx, xp);
            if (!m) {
              std::fprintf(stderr, "%s: refine: %s\n", tag, m.error().message.c_str());
              return 1;
            }
            best = t3;
            best.pool_model = std::move(*m);
            best.refine_model = std::move(kept_models);
            stage_scores = xs;
            stage_boxes = cur;
            stage_labels = xlabels;
          }
        }
        const double refine_s =
            std::chrono::duration<double>(std::chrono::steady_clock::now() - tr).count();
        std::fprintf(stderr,
                     "%s: refine: %zu stage(s), pooled 2-fold AP + AP50 %.4f -> %.4f (soft-NMS "
                     "power %g at IoU %g) (%.0f s)\n",
                     tag, best.refine_model.size() / 4, before_refine, current, best.variant_soft,
                     best.variant_iou, refine_s);
        refine_info = {
            {"features", rs.nr},         {"trees", refine_rounds},
            {"max_depth", refine_depth}, {"eta", refine_eta},
            {"min_iou", refine_min_iou}, {"cv_objective_before", before_refine},
            {"stages", stages},          {"cv_objective_pool_trees_on_moved_boxes", moved_obj},
            {"kept", keep_refine},       {"cv_objective_after", current}};
      }
      // 7. The learned ranking (LocalizeConfig::rank_model): boosted trees from each pooled box's
      // rank_features() (its pool-model score among the frame's other boxes and theirs) to its
      // soft label, fitted on one half of the images and scored on the other (stacking on the
      // pool model's cross-validated scores), kept if that raises the pooled objective; then
      // soft-NMS is chosen again and the trees are refitted on all images. (Labels from the
      // greedy COCO matching in the pool model's order instead, 1 only for the box that ranks
      // for its object, lowered the objective: 1.330 against 1.336.)
      if (keep && rank_rounds > 0) {
        const auto tk = std::chrono::steady_clock::now();
        constexpr int nk = component::kRankFeatures;
        std::vector<std::vector<float>> krows(cache.size());
        std::vector<component::Box> boxes;
        for (std::size_t k = 0; k < cache.size(); ++k) {
          boxes = stage_boxes[k];
          for (std::size_t i = 0; i < boxes.size(); ++i) boxes[i].score = stage_scores[k][i];
          krows[k].resize(boxes.size() * nk);
          component::localize_detail::rank_features(
              boxes.data(), static_cast<int>(boxes.size()), static_cast<float>(cache[k].width),
              static_cast<float>(cache[k].height), krows[k].data());
        }
        TreeFitParams kp;
        kp.rounds = rank_rounds;
        kp.max_depth = rank_depth;
        kp.eta = rank_eta;
        auto cv = cv_scores(krows, stage_labels, fold, nk, kp);
        if (!cv) {
          std::fprintf(stderr, "%s: rank: %s\n", tag, cv.error().message.c_str());
          return 1;
        }
        const std::vector<std::vector<float>>& ks = *cv;
        const double before_rank = current;
        const double rank_obj =
            pooled_cv_objective(members, best, fold, cache, *gt, &ks, &stage_boxes);
        const bool keep_rank = rank_force || rank_obj > current + 1e-9;
        if (keep_rank) {
          current = rank_obj;
          best = choose_soft_nms(members, best, fold, cache, *gt, &ks, &stage_boxes, &current);
          auto m = fit_rows(krows, stage_labels, std::vector<char>(cache.size(), 1), nk, kp);
          if (!m) {
            std::fprintf(stderr, "%s: rank: %s\n", tag, m.error().message.c_str());
            return 1;
          }
          best.rank_model = std::move(*m);
        }
        const double rank_s =
            std::chrono::duration<double>(std::chrono::steady_clock::now() - tk).count();
        std::fprintf(stderr,
                     "%s: rank: %d trees of depth %d -> pooled 2-fold AP + AP50 %.4f -> %.4f "
                     "(soft-NMS power %g at IoU %g): %s (%.0f s)\n",
                     tag, rank_rounds, rank_depth, before_rank, current, best.variant_soft,
                     best.variant_iou, keep_rank ? "kept" : "not kept", rank_s);
        rank_info = {{"features", nk},
                     {"trees", rank_rounds},
                     {"max_depth", rank_depth},
                     {"eta", rank_eta},
                     {"cv_objective_before", before_rank},
                     {"cv_objective_trees", rank_obj},
                     {"kept", keep_rank},
                     {"cv_objective_after", current}};
      }
      const double pool_s =
          std::chrono::duration<double>(std::chrono::steady_clock::now() - tp).count();
      std::fprintf(stderr,
                   "%s: pool model: %zu boxes, pooled 2-fold AP + AP50 %.4f -> %.4f (depth %d, "
                   "soft-NMS power %g at IoU %g): %s (%.0f s)\n",
                   tag, total, before_pool, current, pick_depth, best.variant_soft,
                   best.variant_iou, keep ? "kept" : "not kept", pool_s);
      pool_info = {{"boxes", total},
                   {"features", nf},
                   {"trees", pool_rounds},
                   {"max_depth", pick_depth},
                   {"eta", TreeFitParams{}.eta},
                   {"cv_objective_before", before_pool},
                   {"cv_objective_trees", pick_obj},
                   {"cv_objective_after", current},
                   {"kept", keep}};
    }
    nlohmann::ordered_json names = nlohmann::ordered_json::array();
    for (std::size_t c : chosen) {
      LocalizeConfig v = cands[c].cfg;
      const LogisticFit& f = scored[c + 1].fit_all;
      v.rescore = true;
      v.rescore_bias = static_cast<float>(f.bias);
      for (int j = 0; j < component::kRescoreFeatures; ++j)
        v.rescore_weight[j] = static_cast<float>(f.weight[j]);
      best.variants.push_back(v);
      names.push_back(cands[c].name);
    }
    if (!chosen.empty()) {
      const Score sc = evaluate(best, s, cache, *gt);
      record(best, sc);
      std::fprintf(stderr, "%s: with %zu variants on the whole set -> AP %.4f AP50 %.4f\n", tag,
                   chosen.size(), sc.ap, sc.ap50);
      best_score = sc;
    }
    variants_info = {{"candidates", cands.size()},
                     {"cv_objective_before", alone},
                     {"cv_objective_without_agreement", before_support},
                     {"cv_objective_without_soft_nms", before_soft},
                     {"added_under_soft_nms", chosen.size() - before_regrow},
                     {"cv_objective_after", current},
                     {"chosen", names}};
  }

  nlohmann::ordered_json j;
  j["_tuned_on"] = {{"set", fs::path(set_dir).filename().string()},
                    {"images", cache.size()},
                    {"annotations", gt->annotations.size()},
                    {"AP", best_score.ap},
                    {"AP50", best_score.ap50},
                    {"rescore", rescore_info},
                    {"variants", variants_info},
                    {"pool_model", pool_info},
                    {"refine_model", refine_info},
                    {"rank_model", rank_info},
                    {"tool", "anomnovic-train localize"}};
  {
    std::ofstream f(out);
    f << component::localize_config_to_json(best, j.dump());
    if (!f) {
      std::fprintf(stderr, "%s: cannot write %s\n", tag, out.c_str());
      return 1;
    }
  }
  if (!report.empty()) {
    std::ofstream f(report);
    f << nlohmann::json({{"normal_error_percentiles",
                          {{"99", scales[0]}, {"99.5", scales[1]}, {"99.9", scales[2]}}},
                         {"evaluations", evals}})
             .dump(1)
      << "\n";
  }
  std::printf("best: AP %.4f AP50 %.4f (%zu evaluations) -> %s\n", best_score.ap, best_score.ap50,
              evals.size(), out.c_str());
  return 0;
}

}  // namespace anomnovic::training
