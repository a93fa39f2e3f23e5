// localize.hpp: the MAE's five output maps -> class-agnostic anomaly boxes in frame pixels
// (AnomNOVIC §3.3-3.4; docs/localization.md lists every parameter, its default and how to tune
// it).
//
//   auto loc = Localizer::configure(LocalizeConfig{}, 224, 32);   // allocates, validates
//   if (!loc) { report(loc.error().message); }
//   Box boxes[32];
//   int n = loc->run(mae_out, mae_in, 1920, 1440, boxes);          // per frame: no alloc
//
// Per frame (S = map_size, maps are planar row-major [c][y][x]):
//  1. P_t = sigmoid(mae_out[3]), P_a = sigmoid(mae_out[4]).
//  2. P_t is smoothed by a circular mean filter (disc dx^2 + dy^2 <= r^2, r = 4 -> 9x9 window,
//     49 taps) and thresholded: M_t = (filtered > table_threshold).
//  3. Anomaly mask M_a = (P_a * M_t > anomaly_threshold).
//  4. S_r = min(M_t * sum_c w_c |Î_c - I_c| / recon_scale, 1) in the MAE's normalised space (w_c =
//     recon_channel_weight, default 1; set w_c = std_c for de-normalised [0,1] RGB errors);
//     recon mask M_r = (S_r > recon_threshold).
//  5. Connected components (4- or 8-connected) of M_a and M_r with area >= min_area; labels are
//     assigned in raster order of each component's first pixel; at most max_components per type
//     are kept (later ones in raster order are dropped and counted in dropped_components()).
// 5b. Optional (split_depth > 0): components with two or more distance-transform cores are
//     split into the cores' geodesic Voronoi parts (see LocalizeConfig::split_depth).
//  6. Component score = mean of the lower half of its score values (P_a * M_t for M_a, S_r for
//     M_r): sort ascending, mean of the first ceil(n/2) values.
//     With score_mix m > 0: (1 - m) * that + m * the mean of the other map over its pixels.
//  7. Dedupe: greedy NMS over the union of both sets, by score descending (ties: mask-based
//     first, then raster order): a box is dropped if its box IoU with an already kept box is >
//     merge_iou. A kept box that suppressed a box of the other type gets source kMerged.
//  8. Multi-intersect filter: among the survivors of 7, a box is dropped if at least
//     multi_intersect_count survivors of the other type have intersection / min(area own, area
//     other) > multi_intersect_frac (flags are computed for all boxes first, then applied).
//  9. Score adjustment: score' = score * max(score_floor, best), best = the highest IoU (box IoU,
//  or
//     segmentation IoU if use_mask_iou) with any component of the other type found in step 5
//     (before steps 7 and 8). Boxes with score' < min_score are dropped (after step 11 instead
//     when rescore is on).
// 10. Box [x0, x1) x [y0, y1) in map pixels -> frame pixels by x * W/S, y * H/S (the frame was
//     squash-resized to S x S), clipped to the frame; sorted by score descending (stable), at most
//     max_detections (cut after step 11).
// 11. Optional (rescore): every box surviving 9 gets score'' = sigmoid(rescore_bias + sum_k
//     rescore_weight[k] * f_k) over the box features of rescore_features() (its step-9 score,
//     size, shape, rank, source, fill, the maps inside and around it, and overlaps with the other
//     boxes of the frame), a logistic model that `anomnovic-train localize` fits on a validation
//     set; boxes are re-sorted by score'' (stable) before the max_detections cut; boxes with
//     score'' < min_score are dropped.
// 12. Optional (variants): every variant configuration runs steps 1-11 on the same maps (each with
//     its own thresholds and learned score, at most max_detections boxes each); the boxes of this
//     configuration and of its variants are pooled, sorted by score (stable: this configuration
//     first, then the variants in order) and deduplicated by greedy NMS (box IoU > variant_iou
//     with a kept box drops a box; with variant_soft p > 0 its score is multiplied by
//     (1 - IoU)^p instead, soft-NMS), then cut to max_detections and min_score. With a pool
//     model, every pooled box's score is first replaced by the model's score of its
//     pool_features() (its score, how the other members' boxes overlap, contain or split it, its
//     own step-11 features and its member), boosted trees that `anomnovic-train localize` fits.
//     With a box refinement, every pooled box's edges first move by regression trees over its
//     pool features and edge_features() (the maps in strips across each side), and the pool
//     model scores the moved box (its row extended by the moved box's edge features and shifts).
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

enum class BoxSource : std::uint8_t {
  kMask = 0,    // connected component of the binary anomaly mask
  kRecon = 1,   // connected component of the binary reconstruction-error mask
  kMerged = 2,  // survivor of a cross-type dedupe (IoU > merge_iou with the other type)
};

// A detection in frame pixels: [x, x + w) x [y, y + h), continuous coordinates.
struct Box {
  float x = 0.0f;
  float y = 0.0f;
  float w = 0.0f;
  float h = 0.0f;
  float score = 0.0f;
  BoxSource source = BoxSource::kMask;
  float fill = 0.0f;  // the component's pixels / its box's pixels (map pixels), in (0, 1]
  // The maps around the box (step 10, for step 11's features), over its map pixels ("in") and
  // over the ring of the box grown by a quarter of its width / height on each side (at least one
  // pixel, clipped to the map; the box itself when the ring is empty): the mean anomaly
  // probability (sigmoid of the logit, not table-masked), the mean weighted reconstruction error
  // over recon_scale (not clipped) and, on the ring, the mean table probability (unfiltered).
  float anomaly_in = 0.0f;
  float anomaly_ring = 0.0f;
  float recon_in = 0.0f;
  float recon_ring = 0.0f;
  float table_ring = 0.0f;
};

enum class FilterBorder : std::uint8_t {
  kValidMean = 0,  // mean over the disc taps that lie inside the map (no border bias)
  kZero = 1,       // taps outside the map count as 0 (sum / full tap count; erodes at borders)
};

// Step 11's box features, in this order (rescore_features() computes them; the JSON names them).
inline constexpr const char* kRescoreFeatureNames[] = {
    "score",    "score_sq",   "log_area",  "log_area_sq", "log_aspect", "abs_log_aspect",
    "rank",     "count",      "max_iou",   "contains",    "contained",  "center_y",
    "center_x", "is_recon",   "is_merged", "fill",        "anomaly_in", "anomaly_ring",
    "recon_in", "recon_ring", "table_ring"};
inline constexpr int kRescoreFeatures =
    static_cast<int>(sizeof(kRescoreFeatureNames) / sizeof(kRescoreFeatureNames[0]));

// Step 12's pool model (ours, not in the paper): a boosted tree ensemble (fitted by
// `anomnovic-train localize` with XGBoost and stored in the JSON) that scores each pooled box from
// its pool_features(). A tree is a flat node array, the root first; a split node sends a feature
// value x to its left child if x < value, else to left + 1; a leaf carries its value. The score
// is sigmoid(base_margin + the sum of the leaves reached, in tree order, in float).
struct PoolTreeNode {
  std::int32_t feature = -1;  // the split's feature index, or -1 for a leaf
  float value = 0.0f;         // the split threshold, or the leaf's value
  std::int32_t left = -1;     // the left child's index in the tree (right = left + 1); leaf: -1
};
struct PoolModel {
  int features = 0;  // the feature count it was fitted on: pool_feature_count(members)
  float base_margin = 0.0f;
  std::vector<std::int32_t> tree_start;  // per tree: the index of its root in nodes
  std::vector<PoolTreeNode> nodes;       // every tree's nodes, tree after tree
  bool empty() const noexcept { return tree_start.empty(); }
  // One past tree t's last node in nodes.
  std::size_t tree_end(std::size_t t) const noexcept {
    return t + 1 < tree_start.size() ? static_cast<std::size_t>(tree_start[t + 1]) : nodes.size();
  }
};

// The pool model's box features, in this order (pool_features() computes them): 11 of the pool,
// then the box's own kRescoreFeatures (as its member's step 11 saw them), then one indicator per
// pool member.
inline constexpr const char* kPoolFeatureNames[] = {
    "score_logit",    "support_07", "support_05", "parts_sum", "parts_max", "containers_sum",
    "containers_max", "agree_max",  "split_pair", "log_area",  "in_split"};
inline constexpr int kPoolOwnFeatures =
    static_cast<int>(sizeof(kPoolFeatureNames) / sizeof(kPoolFeatureNames[0]));
inline constexpr int kPoolBaseFeatures = kPoolOwnFeatures + kRescoreFeatures;
constexpr int pool_feature_count(int members) noexcept { return kPoolBaseFeatures + members; }

// Step 12's box refinement (ours): four tree ensembles per stage (left, top, right, bottom edge;
// regression trees, fitted by `anomnovic-train localize`) move each pooled box's edges. Their
// features are the box's pool_features() row followed by kEdgeFeatures from edge_features() of
// the box as the previous stages left it (refine_feature_count() in all): for each side,
// kEdgeStrips strips parallel to it, each a tenth of the box's width (left / right sides) or
// height (top / bottom) deep and as long as the box's side, starting kEdgeStripOffsets[k] box
// sizes from the side (negative = outside the box, positive = inside); per strip the mean
// anomaly probability, reconstruction error and table probability (the step-10 maps), -1 where the
// strip lies off the map.
inline constexpr int kEdgeStrips = 6;
inline constexpr float kEdgeStripOffsets[kEdgeStrips] = {-0.3f, -0.2f, -0.1f, 0.0f, 0.1f, 0.2f};
inline constexpr int kEdgeFeatures = 4 * kEdgeStrips * 3;
constexpr int refine_feature_count(int members) noexcept {
  return pool_feature_count(members) + kEdgeFeatures;
}
// An edge moves by at most this many box widths / heights.
inline constexpr float kMaxEdgeShift = 0.5f;
// With a box refinement the pool model scores the moved box: its row is the box's
// pool_features() (of the boxes as pooled), then edge_features() of the moved box, then the
// four edge shifts that moved it (moved_shifts()).
inline constexpr int kMovedFeatures = kEdgeFeatures + 4;
constexpr int pool_model_feature_count(int members, bool refine) noexcept {
  return pool_feature_count(members) + (refine ? kMovedFeatures : 0);
}

// Step 12's learned ranking (ours): after the pool model has scored every pooled box (the moved
// box, with a refinement), a second tree ensemble scores it again (the same soft label: how good
// a box it is) knowing how the frame's other pooled boxes and their pool-model scores sit around
// it (rank_features(), in this order): a fragment of an object that is already boxed well, a
// second box on it, or a box around two well-scored boxes can lose to them.
inline constexpr const char* kRankFeatureNames[] = {
    "score",        "score_rel",       "rank",     "dup_07",      "dup_05",
    "dup_03",       "higher_03",       "cont_max", "cont_higher", "parts_max",
    "parts_sum",    "split_pair",      "in_split", "leader_iou",  "leader_score",
    "leader_cover", "leader_log_area", "log_area", "cluster_05",  "log_aspect"};
inline constexpr int kRankFeatures =
    static_cast<int>(sizeof(kRankFeatureNames) / sizeof(kRankFeatureNames[0]));

// Every value is unknown upstream ([?] in models.md §3.4); the defaults are starting points to be
// tuned on a trained model (docs/localization.md).
struct LocalizeConfig {
  int table_filter_radius = 4;  // disc radius; 4 gives the paper's circular 9x9 mean filter
  FilterBorder table_filter_border = FilterBorder::kValidMean;  // taps outside the map
  float table_threshold = 0.5f;                                 // M_t = filtered table prob > this
  float anomaly_threshold = 0.5f;                               // M_a = masked anomaly prob > this
  // s_r: the weighted L1 error over the 3 channels at which S_r saturates at 1. In ImageNet-
  // normalised space (std ~0.225) 1.0 is about 0.075 absolute [0,1] error per channel.
  float recon_scale = 1.0f;
  float recon_channel_weight[3] = {1.0f, 1.0f, 1.0f};  // w_c in S_r; std_c de-normalises
  float recon_threshold = 0.5f;                        // M_r = S_r > this
  int connectivity = 8;                                // 4 or 8
  int min_area = 16;                  // components with fewer map pixels are dropped (224^2 map)
  int max_components = 256;           // per type and frame (bounds the buffers)
  float merge_iou = 0.65f;            // paper: pairs with box IoU > 0.65 keep the higher score
  float multi_intersect_frac = 0.5f;  // intersection / min(area) above which boxes "intersect"
  int multi_intersect_count = 2;      // drop a box intersecting at least this many of the other
  float score_floor = 0.5f;           // score' = score * max(score_floor, best IoU); 1 disables
  bool use_mask_iou = false;          // best IoU from segmentations instead of boxes
  float min_score = 0.0f;             // drop boxes whose final score (9 or 11) is below this
  // Step 6 (ours): score = (1 - score_mix) * lower-half mean of the component's own map +
  // score_mix * mean of the other map (S_r for a mask component, P_a * M_t for a recon one) over
  // the component's pixels, so that a box both maps agree on ranks higher. 0 = the paper's score.
  float score_mix = 0.0f;
  // Step 5b (ours, not in the paper): split a component at its necks. 0 = off. Otherwise the
  // component's cores (pixels at chamfer distance >= split_depth map pixels from its outside) are
  // labelled; with two or more cores every pixel goes to the geodesically nearest core and each
  // part becomes a component of its own (parts under min_area are dropped). Touching objects
  // whose union has a waist narrower than 2 * split_depth come apart; convex blobs stay whole.
  int split_depth = 0;
  // A core seeds a part only if its deepest pixel lies at least split_rise map pixels deeper
  // than split_depth; shallower cores (e.g. the two ends of an object with a slight waist) join
  // the parts around them.
  int split_rise = 0;
  // Not a Localizer step: the MAE shift ensemble per axis that produces the maps (mae_shifts.hpp;
  // 1 = the plain MAE, k = k^2 copies shifted by patch / k). It belongs with the thresholds
  // because they are tuned on its maps. Callers that run the MAE (Pipeline, `anomnovic detect`,
  // `anomnovic-train localize`) apply it; the Localizer only range-checks it.
  int mae_shifts = 1;
  // Also for the MAE's callers: the ensemble's zoom (mae_shifts.hpp): the frame is squash-resized
  // to an R x R map, R = round(S * mae_zoom), covered by overlapping MAE windows; the Localizer
  // then runs on R x R maps (min_area is in map pixels). 1 = the MAE's own size.
  float mae_zoom = 1.0f;
  // Step 11 (ours, not in the paper): a learned score. false = scores as in steps 6-9.
  bool rescore = false;
  float rescore_bias = 0.0f;
  float rescore_weight[kRescoreFeatures] = {};  // per feature, kRescoreFeatureNames order
  // Step 12 (ours, not in the paper): variant configurations run on the same maps, their boxes
  // pooled with this one's by score and deduplicated by NMS at variant_iou. Each needs the same
  // mae_shifts / mae_zoom and no variants of its own. Empty = off (steps 1-11 only). Meaningful
  // with the learned score on everywhere: its scores are calibrated across configurations.
  std::vector<LocalizeConfig> variants;  // at most kMaxVariants
  float variant_iou = 0.65f;
  // Step 12's agreement term: before the NMS, each pooled box's score becomes
  // sigmoid(logit(score) + variant_support * k / V), k = how many of the other V pool members
  // (the configuration and its variants) have a box with box IoU > variant_support_iou with it.
  // 0 = off.
  float variant_support = 0.0f;
  float variant_support_iou = 0.7f;
  // Step 12's NMS made soft (Bodla et al. 2017, linear): 0 = greedy NMS; p > 0: a box with box
  // IoU > variant_iou with a kept box stays, its score times (1 - IoU)^p, and the next kept box is
  // the highest-scored of the rest. Alternatives to a kept box then rank low instead of vanishing,
  // which pays at the high COCO IoU thresholds.
  float variant_soft = 0.0f;
  // Step 12's learned pool score: empty = off. Otherwise every pooled box's score becomes
  // pool_model_score() of its pool_features() before the NMS (in place of the agreement term,
  // which must then be 0). Needs the learned score (rescore) here and in every variant, and
  // features == pool_model_feature_count(1 + variants.size(), refine()).
  PoolModel pool_model;
  // Step 12's learned box refinement: empty = off. Otherwise stages of four ensembles each
  // (refine_model[4 * stage + e], e = 0 left, 1 top, 2 right, 3 bottom), at most
  // kMaxRefineStages: each predicts from a pooled box's refine features (pool_features() of the
  // box as pooled, then edge_features() of the box as the previous stages left it;
  // refine_feature_count() in all) how far that edge moves, in units of the box's width (left,
  // right) or height (top, bottom), positive = right / down, clamped to [-kMaxEdgeShift,
  // kMaxEdgeShift]. The pool model then scores the moved box (its features then are
  // pool_model_feature_count(members, true)); the NMS follows. Needs the pool model.
  std::vector<PoolModel> refine_model;
  bool refine() const noexcept { return !refine_model.empty(); }
  // Step 12's learned ranking: empty = off. Otherwise, after the pool model, every pooled box's
  // score becomes pool_model_score() of its rank_features() (features == kRankFeatures), computed
  // from every pooled box's pool-model score at once; the NMS follows. Needs the pool model.
  PoolModel rank_model;
};
inline constexpr int kMaxVariants = 32;
inline constexpr int kMaxRefineStages = 4;

// A connected component in map pixels (debug / tests): box [x0, x1) x [y0, y1).
struct Component {
  int x0 = 0, y0 = 0, x1 = 0, y1 = 0;
  int area = 0;
  float score = 0.0f;  // step 6 score (lower-half mean, score_mix), before adjustment
};

class Localizer {
 public:
  // Validates cfg (ranges; errors name the field and the value) and preallocates every buffer
  // for map_size x map_size maps and max_detections output boxes.
  static runtime::Expected<Localizer> configure(const LocalizeConfig& cfg, int map_size,
                                                int max_detections);

  // mae_out: [5][S][S] (RGB reconstruction 0..2, table logit 3, anomaly logit 4); mae_in:
  // [3][S][S], the MAE input in the same normalised space. Writes at most max_detections boxes to
  // `out` and returns their count, or -1 if frame_w or frame_h <= 0 (nothing written). No heap
  // allocation, no lock, no throw.
  int run(const float* mae_out, const float* mae_in, int frame_w, int frame_h, Box* out) noexcept;

  // Intermediate results of the last run() (valid until the next run), S x S row-major.
  std::span<const float> table_filtered() const noexcept { return table_filt_; }
  std::span<const std::uint8_t> table_mask() const noexcept { return table_mask_; }
  std::span<const float> anomaly_prob() const noexcept { return anom_prob_; }  // P_a * M_t
  std::span<const std::uint8_t> anomaly_mask() const noexcept { return anom_mask_; }
  std::span<const float> recon_score() const noexcept { return recon_score_; }  // S_r
  std::span<const std::uint8_t> recon_mask() const noexcept { return recon_mask_; }
  std::span<const Component> mask_components() const noexcept {
    return {comps_[0].data(), static_cast<std::size_t>(n_comps_[0])};
  }
  std::span<const Component> recon_components() const noexcept {
    return {comps_[1].data(), static_cast<std::size_t>(n_comps_[1])};
  }
  // The last run's three summed-area tables of box_context() / edge_features() (anomaly
  // probability, weighted reconstruction error, table probability), each (S + 1)^2.
  std::span<const double> context_tables() const noexcept { return sat_; }
  // Over max_components in the last run (this configuration's and its variants').
  int dropped_components() const noexcept;
  int map_size() const noexcept { return size_; }
  int max_detections() const noexcept { return max_det_; }
  const LocalizeConfig& config() const noexcept { return cfg_; }

 private:
  struct Cand {
    int type;  // 0 mask, 1 recon
    int index;
    float score;
    bool alive;
    bool merged;
  };
  Localizer() = default;
  std::size_t sat_stride() const noexcept {
    return static_cast<std::size_t>(size_ + 1) * static_cast<std::size_t>(size_ + 1);
  }
  // Steps 1-11 into boxes_; returns the box count before the max_detections cut. A variant gets
  // its configuration's Localizer (which ran this frame first) as `shared`.
  int run_steps(const float* mae_out, const float* mae_in, int frame_w, int frame_h,
                const Localizer* shared) noexcept;
  void components(int type, const std::uint8_t* mask, const float* score) noexcept;
  // Step 5b on the component in queue_[0, area) (its pixels labelled kVisiting, bounding box
  // [x0, x1] x [y0, y1] inclusive): returns the number of cores; when >= 2, part_[p] holds the
  // core index of every pixel p of the component.
  int split_cores(int area, int x0, int y0, int x1, int y1, const std::int32_t* labels) noexcept;
  // A component (or part) of `area` pixels: dropped under min_area, else kept if there is room.
  void emit(int type, const std::int32_t* pixels, int area, const float* score,
            std::int32_t* labels) noexcept;

  LocalizeConfig cfg_;
  int size_ = 0;
  int max_det_ = 0;
  std::vector<float> table_prob_, table_filt_, anom_prob_, recon_score_;
  std::vector<double> prefix_;  // (S + 1) per row, for the disc filter
  std::vector<std::uint8_t> table_mask_, anom_mask_, recon_mask_;
  std::vector<std::int32_t> labels_[2];   // kept component index per pixel, or -1
  std::vector<std::int32_t> queue_;       // BFS queue = the component's pixels
  std::vector<float> values_;             // score values of one component
  std::vector<std::int32_t> dist_;        // chamfer distance (3-4 units) inside a component (5b)
  std::vector<std::int32_t> part_;        // core / part index per pixel of a component (5b)
  std::vector<std::int32_t> queue2_;      // core BFS, then the pixels grouped by part (5b)
  std::vector<std::int32_t> part_start_;  // per part: offset into queue2_ (5b)
  std::vector<std::int32_t> core_peak_;   // per core: deepest distance, then its part (5b)
  std::vector<Component> comps_[2];
  int n_comps_[2] = {0, 0};
  int dropped_ = 0;
  std::vector<std::int32_t> inter_;  // [max_components][max_components] pixel intersections
  std::vector<float> best_iou_[2];
  std::vector<Cand> cands_;
  std::vector<std::uint8_t> drop_;
  std::vector<Box> boxes_;           // step 10: every surviving box in frame pixels
  std::vector<Localizer> variants_;  // step 12
  std::vector<float> anom_sig_;      // sigmoid(anomaly logit) on every pixel
  std::vector<float> recon_l1_;      // sum_c w_c |Î_c - I_c| on every pixel
  // Summed-area tables ((S + 1)^2 each) of anom_sig_, recon_l1_ and the table probability, for
  // the Box context fields; a variant with its configuration's channel weights reads its
  // configuration's (empty here).
  std::vector<double> sat_;
  std::vector<Box> pooled_;                  // step 12: (1 + variants) * max_detections boxes
  std::vector<std::uint8_t> pooled_member_;  // step 12: which member each pooled box came from
  // Step 11: the features of every survivor (kRescoreFeatures per box, in step-10 order), the
  // survivors' order by the new score (boxes_[r]'s features are row order_[r]) and a copy of
  // the boxes for the reordering.
  std::vector<float> step_features_;
  std::vector<std::int32_t> order_;
  std::vector<Box> box_copy_;
  // Step 12 with a pool model: the pooled boxes' kRescoreFeatures and pool_features() rows.
  std::vector<float> pooled_features_, pool_features_;
  std::vector<float> refine_row_;  // step 12 with box refinement: one box's refine features
  std::vector<float> rank_rows_;   // step 12 with the learned ranking: kRankFeatures per pooled box
};

// Building blocks (exposed for tests; all no-alloc, buffers supplied by the caller).
namespace localize_detail {

// Number of taps of the disc dx^2 + dy^2 <= r^2.
int disc_tap_count(int radius) noexcept;
// Circular mean filter of in [S][S] into out; prefix holds S * (S + 1) doubles.
void circular_mean_filter(const float* in, int size, int radius, FilterBorder border,
                          double* prefix, float* out) noexcept;
// Mean of the ceil(n/2) smallest values (reorders `values`); 0 for n == 0.
float lower_half_mean(float* values, int n) noexcept;
// IoU of boxes [x0, x1) x [y0, y1); 0 if both are empty.
float box_iou(const Component& a, const Component& b) noexcept;
// Intersection area / min(area a, area b) of the boxes; 0 if either is empty.
float box_intersect_over_min(const Component& a, const Component& b) noexcept;
// Step 11's features of boxes[i] among boxes[0, n) (one frame, sorted by score descending, so
// that i is the rank), written to f[kRescoreFeatures]: score s, s^2, ln(a) and ln(a)^2 with a =
// box area / frame area + 1e-6, ln(max(w, 1) / max(h, 1)), its absolute value, rank / 10, n / 10,
// the highest box IoU with another box, the number of other boxes with > 70 % of their area inside
// this one, the number that hold > 70 % of this one, centre y / frame_h, centre x / frame_w,
// 1 if its source is kRecon, 1 if kMerged, its fill, and its anomaly_in, anomaly_ring, recon_in,
// recon_ring and table_ring.
void rescore_features(const Box* boxes, int n, int i, float frame_w, float frame_h,
                      float* f) noexcept;
// sigmoid(bias + w . f) in double, as float.
float rescore_score(const float* weight, float bias, const float* f) noexcept;
// Summed-area table of in [S][S] into out [(S + 1)][(S + 1)]: out[y][x] = the sum of in over
// rows < y and columns < x (double).
void summed_area(const float* in, int size, double* out) noexcept;
// Step 10's context fields of box (map pixels [x0, x1) x [y0, y1), non-empty, inside the map) from
// three summed-area tables of summed_area() at sat + k stride (k = 0 anomaly probability, 1
// reconstruction error, 2 table probability): the means inside and over the ring of the box grown
// by max(1, round(w / 4)) columns and max(1, round(h / 4)) rows on each side, clipped to the map
// (the inside when the ring is empty); the error means times inv_scale.
void box_context(const double* sat, std::size_t stride, int size, int x0, int y0, int x1, int y1,
                 float inv_scale, Box* box) noexcept;
// Stable sort of boxes[0, n) by score descending (insertion sort: no allocation; steps 11, 12).
void sort_by_score(Box* boxes, int n) noexcept;
// Step 12's dedupe, in place: stable sort of boxes[0, n) by score descending (sort_by_score),
// then greedy NMS (a box whose IoU with a kept box is > iou is dropped), keeping at most
// max_keep boxes with score >= min_score at the front. Returns their count. With soft = p > 0,
// soft-NMS: repeatedly the highest-scored remaining box (the first of equals) is kept and every
// remaining box with IoU > iou with it has its score multiplied by (1 - IoU)^p; it stops at
// max_keep boxes or when the best remaining score is below min_score (O(n^2), no allocation).
int pool_nms(Box* boxes, int n, float iou, int max_keep, float min_score,
             float soft = 0.0f) noexcept;
// Step 12's agreement term, in place: boxes[i] comes from pool member member[i] (of `members`,
// at most kMaxVariants + 1); its score becomes sigmoid(logit(s) + weight * k / (members - 1)), k =
// the number of other members with a box of box IoU > iou with it (s clamped to [1e-6, 1 - 1e-6]).
void pool_support(Box* boxes, const std::uint8_t* member, int n, int members, float iou,
                  float weight) noexcept;

// Step 12's pool features of boxes[0, n) (a frame's pool before the NMS: scores from step 11,
// member[i] in [0, members), member_features[i * kRescoreFeatures] the box's step-11 features),
// written to out[i * pool_feature_count(members)], kPoolFeatureNames order: the logit of the
// score (clamped to [1e-6, 1 - 1e-6]); the number of other members with a box of IoU > 0.7,
// then > 0.5, with it, over max(members - 1, 1); over the boxes j that are its parts (> 70 % of
// j inside it and j under half its area): the sum of their scores over members and the highest;
// the same over the boxes it is a part of (its containers); the highest score of an other
// member's box with IoU > 0.5; split_pair, the highest min(s_j, s_k) over two of its parts with
// scores > 0.2 (the first 32 such in pool order) whose IoU is < 0.05; ln(area / frame area +
// 1e-6); in_split, the highest split_pair of its containers; its member features; and 1 at
// kPoolBaseFeatures + member[i] (0 at the other members). O(n^2), no allocation.
void pool_features(const Box* boxes, const std::uint8_t* member, const float* member_features,
                   int n, int members, float frame_w, float frame_h, float* out) noexcept;
// sigmoid(base_margin + the leaves model's trees reach for f, summed in float in tree order).
float pool_model_score(const PoolModel& model, const float* f) noexcept;
// base_margin + the leaves model's trees reach for f, summed in float in tree order (a regression
// ensemble's prediction; pool_model_score() is its sigmoid).
float tree_margin(const PoolModel& model, const float* f) noexcept;
// The kEdgeFeatures of box b (frame pixels, frame_w x frame_h) on size x size maps, from the three
// summed-area tables at sat + k stride of box_context(); the error means times inv_scale.
void edge_features(const double* sat, std::size_t stride, int size, const Box& b, float frame_w,
                   float frame_h, float inv_scale, float* out) noexcept;
// The four edge shifts from box `from` to box `to` (left, top, right, bottom), in from's width /
// height (at least 1e-3).
void moved_shifts(const Box& from, const Box& to, float* out) noexcept;
// Step 12's ranking features of boxes[0, n) (a frame's pooled boxes, their scores the pool
// model's), kRankFeatures per box at out[i * kRankFeatures], kRankFeatureNames order: its score
// s; s over the frame's highest; its rank (the boxes scored higher, or equal and earlier) / 10;
// the highest score of another box at IoU > 0.7, in (0.5, 0.7], in (0.3, 0.5]; the boxes scored
// higher at IoU > 0.3, / 10; over its containers (boxes it is a part of: > 70 % of it inside,
// under half their area) the highest score and the count scored higher / 10; over its parts the
// highest score and the sum; split_pair (the highest min(s_j, s_k) of two of its parts scored >
// 0.05, the first 32 such, with IoU < 0.05) and in_split (its containers' highest split_pair);
// of its leader (the highest-scored box above it with IoU > 0.1) the IoU, the score, the
// fraction of this box inside it and ln(area / leader's area) (0 without one); ln(area / frame
// area + 1e-6); the boxes at IoU > 0.5, / 10; ln(max(w, 1) / max(h, 1)). O(n^2), no allocation.
void rank_features(const Box* boxes, int n, float frame_w, float frame_h, float* out) noexcept;
// Moves b's edges by shift[e] (left, top, right, bottom; clamped to +-kMaxEdgeShift) box widths /
// heights, clipped to the frame; a box that would become empty keeps its edges.
void shift_edges(const float shift[4], float frame_w, float frame_h, Box* b) noexcept;

}  // namespace localize_detail

}  // namespace anomnovic::component
