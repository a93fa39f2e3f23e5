#include "anomnovic/component/localize.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>

namespace anomnovic::component {

using runtime::Status;

namespace localize_detail {

namespace {
constexpr int kMaxRadius = 32;

// Intersection area of two frame-pixel boxes, in double.
double box_intersection(const Box& b, const Box& c) noexcept {
  const double iw = std::max(0.0, std::min<double>(b.x + b.w, c.x + c.w) - std::max(b.x, c.x));
  const double ih = std::max(0.0, std::min<double>(b.y + b.h, c.y + c.h) - std::max(b.y, c.y));
  return iw * ih;
}

double box_area(const Box& b) noexcept { return static_cast<double>(b.w) * b.h; }

// Box IoU (0 for two empty boxes).
double box_iou(const Box& b, const Box& c) noexcept {
  const double inter = box_intersection(b, c);
  const double uni = box_area(b) + box_area(c) - inter;
  return uni > 0.0 ? inter / uni : 0.0;
}

// c's intersection with b (of area area_b), c's area and their IoU (0 for two empty boxes).
struct Overlap {
  double inter, area, iou;
};
Overlap overlap(const Box& b, double area_b, const Box& c) noexcept {
  const double inter = box_intersection(b, c);
  const double area = box_area(c);
  const double uni = area_b + area - inter;
  return {inter, area, uni > 0.0 ? inter / uni : 0.0};
}

// A box of area `part` with `inter` of it inside one of area `whole` is a part of it: more than
// 70 % of it inside, and under half the whole's area (step 12's pool features).
bool is_part(double inter, double part, double whole) noexcept {
  return part > 0.0 && inter > 0.7 * part && part < 0.5 * whole;
}

// Box IoU > iou (false for two empty boxes).
bool iou_above(const Box& b, const Box& c, float iou) noexcept { return box_iou(b, c) > iou; }

// Largest h with h^2 <= r^2 - dy^2, for dy in [-r, r].
void disc_half_widths(int radius, int* hw) noexcept {
  for (int dy = -radius; dy <= radius; ++dy) {
    const int rem = radius * radius - dy * dy;
    int h = 0;
    while ((h + 1) * (h + 1) <= rem) ++h;
    hw[dy + radius] = h;
  }
}
}  // namespace

int disc_tap_count(int radius) noexcept {
  int hw[2 * kMaxRadius + 1];
  disc_half_widths(radius, hw);
  int n = 0;
  for (int i = 0; i <= 2 * radius; ++i) n += 2 * hw[i] + 1;
  return n;
}

void circular_mean_filter(const float* in, int size, int radius, FilterBorder border,
                          double* prefix, float* out) noexcept {
  const int stride = size + 1;
  for (int y = 0; y < size; ++y) {
    double acc = 0.0;
    double* p = prefix + static_cast<std::size_t>(y) * stride;
    p[0] = 0.0;
    const float* row = in + static_cast<std::size_t>(y) * size;
    for (int x = 0; x < size; ++x) {
      acc += row[x];
      p[x + 1] = acc;
    }
  }
  int hw[2 * kMaxRadius + 1];
  disc_half_widths(radius, hw);
  const double full = disc_tap_count(radius);
  for (int y = 0; y < size; ++y) {
    const int dy0 = std::max(-radius, -y);
    const int dy1 = std::min(radius, size - 1 - y);
    for (int x = 0; x < size; ++x) {
      double sum = 0.0;
      int count = 0;
      for (int dy = dy0; dy <= dy1; ++dy) {
        const int h = hw[dy + radius];
        const int xa = std::max(x - h, 0);
        const int xb = std::min(x + h + 1, size);
        const double* p = prefix + static_cast<std::size_t>(y + dy) * stride;
        sum += p[xb] - p[xa];
        count += xb - xa;
      }
      const double denom = border == FilterBorder::kValidMean ? count : full;
      out[static_cast<std::size_t>(y) * size + x] = static_cast<float>(sum / denom);
    }
  }
}

float lower_half_mean(float* values, int n) noexcept {
  if (n <= 0) return 0.0f;
  const int k = (n + 1) / 2;  // ceil(n / 2)
  std::nth_element(values, values + (k - 1), values + n);
  double sum = 0.0;
  for (int i = 0; i < k; ++i) sum += values[i];
  return static_cast<float>(sum / k);
}

void rescore_features(const Box* boxes, int n, int i, float frame_w, float frame_h,
                      float* f) noexcept {
  const Box& b = boxes[i];
  const double area = box_area(b);
  const double la = std::log(area / (static_cast<double>(frame_w) * frame_h) + 1e-6);
  const double lr = std::log(std::max(b.w, 1.0f) / static_cast<double>(std::max(b.h, 1.0f)));
  double max_iou = 0.0;
  int contains = 0, contained = 0;
  for (int j = 0; j < n; ++j) {
    if (j == i) continue;
    const Overlap o = overlap(b, area, boxes[j]);
    max_iou = std::max(max_iou, o.iou);
    if (o.inter > 0.7 * o.area) ++contains;
    if (o.inter > 0.7 * area) ++contained;
  }
  const double s = b.score;
  f[0] = static_cast<float>(s);
  f[1] = static_cast<float>(s * s);
  f[2] = static_cast<float>(la);
  f[3] = static_cast<float>(la * la);
  f[4] = static_cast<float>(lr);
  f[5] = static_cast<float>(std::abs(lr));
  f[6] = static_cast<float>(i / 10.0);
  f[7] = static_cast<float>(n / 10.0);
  f[8] = static_cast<float>(max_iou);
  f[9] = static_cast<float>(contains);
  f[10] = static_cast<float>(contained);
  f[11] = static_cast<float>((b.y + 0.5 * b.h) / frame_h);
  f[12] = static_cast<float>((b.x + 0.5 * b.w) / frame_w);
  f[13] = b.source == BoxSource::kRecon ? 1.0f : 0.0f;
  f[14] = b.source == BoxSource::kMerged ? 1.0f : 0.0f;
  f[15] = b.fill;
  f[16] = b.anomaly_in;
  f[17] = b.anomaly_ring;
  f[18] = b.recon_in;
  f[19] = b.recon_ring;
  f[20] = b.table_ring;
}

float rescore_score(const float* weight, float bias, const float* f) noexcept {
  double z = bias;
  for (int k = 0; k < kRescoreFeatures; ++k) z += static_cast<double>(weight[k]) * f[k];
  return static_cast<float>(1.0 / (1.0 + std::exp(-z)));
}

void summed_area(const float* in, int size, double* out) noexcept {
  const std::size_t row = static_cast<std::size_t>(size) + 1;
  std::fill_n(out, row, 0.0);
  for (int y = 0; y < size; ++y) {
    double* o = out + (static_cast<std::size_t>(y) + 1) * row;
    const double* above = o - row;
    const float* r = in + static_cast<std::size_t>(y) * size;
    double run = 0.0;
    o[0] = 0.0;
    for (int x = 0; x < size; ++x) {
      run += r[x];
      o[x + 1] = above[x + 1] + run;
    }
  }
}

namespace {
double rect_sum(const double* sat, int size, int x0, int y0, int x1, int y1) noexcept {
  const std::size_t row = static_cast<std::size_t>(size) + 1;
  return sat[static_cast<std::size_t>(y1) * row + x1] -
         sat[static_cast<std::size_t>(y0) * row + x1] -
         sat[static_cast<std::size_t>(y1) * row + x0] +
         sat[static_cast<std::size_t>(y0) * row + x0];
}
}  // namespace

void box_context(const double* sat, std::size_t stride, int size, int x0, int y0, int x1, int y1,
                 float inv_scale, Box* box) noexcept {
  const int gx = std::max(1, static_cast<int>(std::lround((x1 - x0) / 4.0)));
  const int gy = std::max(1, static_cast<int>(std::lround((y1 - y0) / 4.0)));
  const int X0 = std::max(0, x0 - gx), Y0 = std::max(0, y0 - gy);
  const int X1 = std::min(size, x1 + gx), Y1 = std::min(size, y1 + gy);
  const double in_area = static_cast<double>(x1 - x0) * (y1 - y0);
  const double ring_area = static_cast<double>(X1 - X0) * (Y1 - Y0) - in_area;
  double in[3], ring[3];
  for (int m = 0; m < 3; ++m) {
    const double* t = sat + m * stride;
    const double si = rect_sum(t, size, x0, y0, x1, y1);
    in[m] = in_area > 0.0 ? si / in_area : 0.0;
    ring[m] = ring_area > 0.0 ? (rect_sum(t, size, X0, Y0, X1, Y1) - si) / ring_area : in[m];
  }
  box->anomaly_in = static_cast<float>(in[0]);
  box->anomaly_ring = static_cast<float>(ring[0]);
  box->recon_in = static_cast<float>(in[1] * inv_scale);
  box->recon_ring = static_cast<float>(ring[1] * inv_scale);
  box->table_ring = static_cast<float>(ring[2]);
}

void sort_by_score(Box* boxes, int n) noexcept {
  for (int i = 1; i < n; ++i) {
    const Box b = boxes[i];
    int j = i;
    for (; j > 0 && boxes[j - 1].score < b.score; --j) boxes[j] = boxes[j - 1];
    boxes[j] = b;
  }
}

int pool_nms(Box* boxes, int n, float iou, int max_keep, float min_score, float soft) noexcept {
  sort_by_score(boxes, n);
  int kept = 0;
  if (soft > 0.0f) {
    for (; kept < n && kept < max_keep; ++kept) {
      int best = kept;
      for (int j = kept + 1; j < n; ++j)
        if (boxes[j].score > boxes[best].score) best = j;
      if (boxes[best].score < min_score) break;
      const Box b = boxes[best];
      for (int j = best; j > kept; --j) boxes[j] = boxes[j - 1];  // the rest keep their order
      boxes[kept] = b;
      for (int j = kept + 1; j < n; ++j) {
        const double v = box_iou(b, boxes[j]);
        if (v > iou) boxes[j].score = static_cast<float>(boxes[j].score * std::pow(1.0 - v, soft));
      }
    }
    return kept;
  }
  for (int i = 0; i < n && kept < max_keep; ++i) {
    const Box& b = boxes[i];
    if (b.score < min_score) break;  // sorted: the rest are lower
    bool keep = true;
    for (int k = 0; k < kept && keep; ++k) keep = !iou_above(b, boxes[k], iou);
    if (keep) boxes[kept++] = b;
  }
  return kept;
}

void pool_support(Box* boxes, const std::uint8_t* member, int n, int members, float iou,
                  float weight) noexcept {
  if (members < 2) return;
  for (int i = 0; i < n; ++i) {
    bool seen[kMaxVariants + 1] = {};
    const Box& b = boxes[i];
    int k = 0;
    for (int j = 0; j < n; ++j) {
      if (member[j] == member[i] || seen[member[j]]) continue;
      if (iou_above(b, boxes[j], iou)) seen[member[j]] = true, ++k;
    }
    const double s = std::clamp(static_cast<double>(b.score), 1e-6, 1.0 - 1e-6);
    const double z = std::log(s / (1.0 - s)) + weight * k / static_cast<double>(members - 1);
    boxes[i].score = static_cast<float>(1.0 / (1.0 + std::exp(-z)));
  }
}

namespace {
// The highest min(s_u, s_v) over two of boxes[parts[0, np)] whose IoU is < 0.05 (0 without such a
// pair): a box holding two separately found objects (pool and ranking features).
double split_pair(const Box* boxes, const int* parts, int np) noexcept {
  double split = 0.0;
  for (int u = 0; u < np; ++u) {
    for (int v = u + 1; v < np; ++v) {
      if (box_iou(boxes[parts[u]], boxes[parts[v]]) < 0.05)
        split = std::max<double>(split, std::min(boxes[parts[u]].score, boxes[parts[v]].score));
    }
  }
  return split;
}

// in_split: column `in` of each box's row (`stride` floats) becomes the highest column `split`
// of its containers' rows (boxes it is a part of).
void fill_in_split(const Box* boxes, int n, std::size_t stride, std::size_t split, std::size_t in,
                   float* out) noexcept {
  for (int i = 0; i < n; ++i) {
    const double area = box_area(boxes[i]);
    float best = 0.0f;
    for (int j = 0; j < n; ++j) {
      if (j == i) continue;
      const Overlap o = overlap(boxes[i], area, boxes[j]);
      if (is_part(o.inter, area, o.area))
        best = std::max(best, out[static_cast<std::size_t>(j) * stride + split]);
    }
    out[static_cast<std::size_t>(i) * stride + in] = best;
  }
}
}  // namespace

void pool_features(const Box* boxes, const std::uint8_t* member, const float* member_features,
                   int n, int members, float frame_w, float frame_h, float* out) noexcept {
  constexpr int kMaxParts = 32;
  const int nf = pool_feature_count(members);
  const double frame = std::max(1.0, static_cast<double>(frame_w) * frame_h);
  const double others = members > 1 ? members - 1 : 1;
  for (int i = 0; i < n; ++i) {
    const Box& b = boxes[i];
    const double area = box_area(b);
    bool seen07[kMaxVariants + 1] = {}, seen05[kMaxVariants + 1] = {};
    int k07 = 0, k05 = 0, np = 0;
    int parts[kMaxParts];
    double parts_sum = 0, parts_max = 0, cont_sum = 0, cont_max = 0, agree = 0;
    for (int j = 0; j < n; ++j) {
      if (j == i) continue;
      const auto [inter, carea, iou] = overlap(b, area, boxes[j]);
      const double sj = boxes[j].score;
      if (member[j] != member[i]) {
        if (iou > 0.7 && !seen07[member[j]]) seen07[member[j]] = true, ++k07;
        if (iou > 0.5) {
          if (!seen05[member[j]]) seen05[member[j]] = true, ++k05;
          agree = std::max(agree, sj);
        }
      }
      if (is_part(inter, carea, area)) {
        parts_sum += sj, parts_max = std::max(parts_max, sj);
        if (sj > 0.2 && np < kMaxParts) parts[np++] = j;
      }
      if (is_part(inter, area, carea)) cont_sum += sj, cont_max = std::max(cont_max, sj);
    }
    const double split = split_pair(boxes, parts, np);
    const double sc = std::clamp(static_cast<double>(b.score), 1e-6, 1.0 - 1e-6);
    float* f = out + static_cast<std::size_t>(i) * nf;
    f[0] = static_cast<float>(std::log(sc / (1.0 - sc)));
    f[1] = static_cast<float>(k07 / others);
    f[2] = static_cast<float>(k05 / others);
    f[3] = static_cast<float>(parts_sum / members);
    f[4] = static_cast<float>(parts_max);
    f[5] = static_cast<float>(cont_sum / members);
    f[6] = static_cast<float>(cont_max);
    f[7] = static_cast<float>(agree);
    f[8] = static_cast<float>(split);
    f[9] = static_cast<float>(std::log(area / frame + 1e-6));
    f[10] = 0.0f;  // in_split: below, once every box's split_pair is known
    std::copy_n(member_features + static_cast<std::size_t>(i) * kRescoreFeatures, kRescoreFeatures,
                f + kPoolOwnFeatures);
    std::fill_n(f + kPoolBaseFeatures, members, 0.0f);
    f[kPoolBaseFeatures + member[i]] = 1.0f;
  }
  fill_in_split(boxes, n, static_cast<std::size_t>(nf), 8, 10, out);
}

void rank_features(const Box* boxes, int n, float frame_w, float frame_h, float* out) noexcept {
  constexpr int kMaxParts = 32;
  constexpr std::size_t nf = kRankFeatures;
  const double frame = std::max(1.0, static_cast<double>(frame_w) * frame_h);
  double top = 0.0;
  for (int i = 0; i < n; ++i) top = std::max<double>(top, boxes[i].score);
  for (int i = 0; i < n; ++i) {
    const Box& b = boxes[i];
    const double area = box_area(b), s = b.score;
    int rank = 0, higher03 = 0, cont_higher = 0, cluster = 0, np = 0, leader = -1;
    int parts[kMaxParts];
    double dup07 = 0, dup05 = 0, dup03 = 0, cont_max = 0, parts_max = 0, parts_sum = 0;
    double leader_iou = 0, leader_inter = 0, leader_area = 0;
    for (int j = 0; j < n; ++j) {
      if (j == i) continue;
      const auto [inter, carea, iou] = overlap(b, area, boxes[j]);
      const double sj = boxes[j].score;
      const bool above = sj > s || (sj == s && j < i);
      rank += above;
      if (iou > 0.7) {
        dup07 = std::max(dup07, sj);
      } else if (iou > 0.5) {
        dup05 = std::max(dup05, sj);
      } else if (iou > 0.3) {
        dup03 = std::max(dup03, sj);
      }
      if (iou > 0.5) ++cluster;
      if (above && iou > 0.3) ++higher03;
      if (is_part(inter, area, carea)) {
        cont_max = std::max(cont_max, sj);
        cont_higher += above;
      }
      if (is_part(inter, carea, area)) {
        parts_max = std::max(parts_max, sj), parts_sum += sj;
        if (sj > 0.05 && np < kMaxParts) parts[np++] = j;
      }
      if (above && iou > 0.1 && (leader < 0 || sj > boxes[leader].score)) {
        leader = j, leader_iou = iou, leader_inter = inter, leader_area = carea;
      }
    }
    const double split = split_pair(boxes, parts, np);
    float* f = out + static_cast<std::size_t>(i) * nf;
    f[0] = static_cast<float>(s);
    f[1] = static_cast<float>(top > 0.0 ? s / top : 0.0);
    f[2] = static_cast<float>(rank / 10.0);
    f[3] = static_cast<float>(dup07);
    f[4] = static_cast<float>(dup05);
    f[5] = static_cast<float>(dup03);
    f[6] = static_cast<float>(higher03 / 10.0);
    f[7] = static_cast<float>(cont_max);
    f[8] = static_cast<float>(cont_higher / 10.0);
    f[9] = static_cast<float>(parts_max);
    f[10] = static_cast<float>(parts_sum);
    f[11] = static_cast<float>(split);
    f[12] = 0.0f;  // in_split: below, once every box's split_pair is known
    f[13] = static_cast<float>(leader_iou);
    f[14] = leader >= 0 ? boxes[leader].score : 0.0f;
    f[15] = static_cast<float>(area > 0.0 ? leader_inter / area : 0.0);
    f[16] = static_cast<float>(
        leader >= 0 && area > 0.0 && leader_area > 0.0 ? std::log(area / leader_area) : 0.0);
    f[17] = static_cast<float>(std::log(area / frame + 1e-6));
    f[18] = static_cast<float>(cluster / 10.0);
    f[19] = std::log(std::max(b.w, 1.0f) / std::max(b.h, 1.0f));
  }
  fill_in_split(boxes, n, nf, 11, 12, out);
}

namespace {
float tree_sum(const PoolModel& model, const float* f) noexcept {
  const std::size_t trees = model.tree_start.size();
  const PoolTreeNode* nodes = model.nodes.data();
  float sum = 0.0f;
  for (std::size_t t = 0; t < trees; ++t) {
    const PoolTreeNode* tree = nodes + model.tree_start[t];
    const PoolTreeNode* node = tree;
    while (node->feature >= 0) node = tree + node->left + (f[node->feature] < node->value ? 0 : 1);
    sum += node->value;
  }
  return sum;
}
}  // namespace

float tree_margin(const PoolModel& model, const float* f) noexcept {
  return model.base_margin + tree_sum(model, f);
}

float pool_model_score(const PoolModel& model, const float* f) noexcept {
  const double z = static_cast<double>(model.base_margin) + tree_sum(model, f);
  return static_cast<float>(1.0 / (1.0 + std::exp(-z)));
}

void edge_features(const double* sat, std::size_t stride, int size, const Box& b, float frame_w,
                   float frame_h, float inv_scale, float* out) noexcept {
  const double kx = size / std::max(1.0, static_cast<double>(frame_w));
  const double ky = size / std::max(1.0, static_cast<double>(frame_h));
  const double x0 = b.x * kx, x1 = (b.x + b.w) * kx, y0 = b.y * ky, y1 = (b.y + b.h) * ky;
  const double w = x1 - x0, h = y1 - y0;
  // The box's extent along a side, in whole map pixels (at least one), clipped to the map.
  auto span = [size](double a, double z, int* lo, int* hi) {
    *lo = std::clamp(static_cast<int>(std::lround(a)), 0, size - 1);
    *hi = std::clamp(static_cast<int>(std::lround(z)), *lo + 1, size);
  };
  int ry0, ry1, rx0, rx1;
  span(y0, y1, &ry0, &ry1);
  span(x0, x1, &rx0, &rx1);
  const double depth_x = 0.1 * w, depth_y = 0.1 * h;
  float* o = out;
  for (int side = 0; side < 4; ++side) {
    for (int k = 0; k < kEdgeStrips; ++k) {
      const double off = kEdgeStripOffsets[k];
      // The strip [a, a + depth) across the side, inward from the edge.
      double a;
      const bool vertical = side == 0 || side == 2;  // left / right: a column strip
      const double depth = vertical ? depth_x : depth_y;
      switch (side) {
        case 0:
          a = x0 + off * w;
          break;
        case 1:
          a = y0 + off * h;
          break;
        case 2:
          a = x1 - off * w - depth;
          break;
        default:
          a = y1 - off * h - depth;
          break;
      }
      int lo = static_cast<int>(std::lround(a));
      int hi = std::max(lo + 1, static_cast<int>(std::lround(a + depth)));
      lo = std::max(lo, 0), hi = std::min(hi, size);
      if (lo >= hi) {
        for (int m = 0; m < 3; ++m) *o++ = -1.0f;
        continue;
      }
      const int sx0 = vertical ? lo : rx0, sx1 = vertical ? hi : rx1;
      const int sy0 = vertical ? ry0 : lo, sy1 = vertical ? ry1 : hi;
      const double area = static_cast<double>(sx1 - sx0) * (sy1 - sy0);
      for (int m = 0; m < 3; ++m) {
        const double mean = rect_sum(sat + m * stride, size, sx0, sy0, sx1, sy1) / area;
        *o++ = static_cast<float>(m == 1 ? mean * inv_scale : mean);
      }
    }
  }
}

void moved_shifts(const Box& from, const Box& to, float* out) noexcept {
  const float w = std::max(from.w, 1e-3f), h = std::max(from.h, 1e-3f);
  out[0] = (to.x - from.x) / w;
  out[1] = (to.y - from.y) / h;
  out[2] = (to.x + to.w - from.x - from.w) / w;
  out[3] = (to.y + to.h - from.y - from.h) / h;
}

void shift_edges(const float shift[4], float frame_w, float frame_h, Box* b) noexcept {
  float d[4];
  for (int e = 0; e < 4; ++e) d[e] = std::clamp(shift[e], -kMaxEdgeShift, kMaxEdgeShift);
  const float x0 = std::clamp(b->x + d[0] * b->w, 0.0f, frame_w);
  const float x1 = std::clamp(b->x + b->w + d[2] * b->w, 0.0f, frame_w);
  const float y0 = std::clamp(b->y + d[1] * b->h, 0.0f, frame_h);
  const float y1 = std::clamp(b->y + b->h + d[3] * b->h, 0.0f, frame_h);
  if (x1 <= x0 || y1 <= y0) return;
  b->x = x0, b->w = x1 - x0, b->y = y0, b->h = y1 - y0;
}

namespace {
long long box_area(const Component& a) noexcept {
  return static_cast<long long>(std::max(a.x1 - a.x0, 0)) * std::max(a.y1 - a.y0, 0);
}
long long box_intersection(const Component& a, const Component& b) noexcept {
  const int w = std::min(a.x1, b.x1) - std::max(a.x0, b.x0);
  const int h = std::min(a.y1, b.y1) - std::max(a.y0, b.y0);
  return w > 0 && h > 0 ? static_cast<long long>(w) * h : 0;
}
}  // namespace

float box_iou(const Component& a, const Component& b) noexcept {
  const long long inter = box_intersection(a, b);
  const long long uni = box_area(a) + box_area(b) - inter;
  return uni > 0 ? static_cast<float>(inter) / static_cast<float>(uni) : 0.0f;
}

float box_intersect_over_min(const Component& a, const Component& b) noexcept {
  const long long m = std::min(box_area(a), box_area(b));
  return m > 0 ? static_cast<float>(box_intersection(a, b)) / static_cast<float>(m) : 0.0f;
}

}  // namespace localize_detail

namespace {

std::string field(const char* name) { return std::string("LocalizeConfig.") + name; }

runtime::Error range_error(const char* name, double v, const char* range) {
  return runtime::make_error(Status::kInvalidArgument, field(name) + ": expected a value in " +
                                                           range + ", got " + std::to_string(v));
}

bool in01(float v) { return std::isfinite(v) && v >= 0.0f && v <= 1.0f; }

runtime::Error tree_error(const std::string& name, const std::string& what) {
  return runtime::make_error(Status::kInvalidArgument, field(name.c_str()) + what);
}

// A tree ensemble's structure (`name` for the errors): feature indices, finite values and
// children that lie after their parent inside the same tree (so that every walk ends at a leaf).
runtime::Result check_trees(const PoolModel& m, const std::string& name) {
  if (!std::isfinite(m.base_margin))
    return tree_error(name, ".base_margin: expected a finite value");
  const std::size_t total = m.nodes.size();
  for (std::size_t t = 0; t < m.tree_start.size(); ++t) {
    const std::string at = ".trees[" + std::to_string(t) + "]";
    const std::size_t begin = static_cast<std::size_t>(m.tree_start[t]);
    const std::size_t end = m.tree_end(t);
    if (m.tree_start[t] < 0 || begin >= end || end > total || (t == 0 && begin != 0)) {
      return tree_error(name, at + ": expected a non-empty node range in order, got start " +
                                  std::to_string(m.tree_start[t]) + " of " + std::to_string(total) +
                                  " nodes");
    }
    const long long size = static_cast<long long>(end - begin);
    for (long long i = 0; i < size; ++i) {
      const PoolTreeNode& node = m.nodes[begin + static_cast<std::size_t>(i)];
      auto bad = [&](const char* what, const std::string& expected) {
        return tree_error(
            name, at + ".node[" + std::to_string(i) + "]." + what + ": expected " + expected);
      };
      if (!std::isfinite(node.value)) return bad("value", "a finite value");
      if (node.feature == -1) continue;
      if (node.feature < 0 || node.feature >= m.features) {
        return bad("feature", "-1 or [0, " + std::to_string(m.features) + "), got " +
                                  std::to_string(node.feature));
      }
      if (node.left <= i || node.left + 1 >= size) {
        return bad("left", "a child in (" + std::to_string(i) + ", " + std::to_string(size - 1) +
                               "), got " + std::to_string(node.left));
      }
    }
  }
  return {};
}

runtime::Result check_pool_model(const LocalizeConfig& cfg) {
  const PoolModel& m = cfg.pool_model;
  auto pool_error = [](const std::string& what) { return tree_error("pool_model", what); };
  if (m.empty()) {
    if (!m.nodes.empty()) return pool_error(".nodes: nodes without trees");
    return {};
  }
  if (!cfg.rescore) return pool_error(": needs the learned score (rescore) on");
  for (std::size_t v = 0; v < cfg.variants.size(); ++v) {
    if (!cfg.variants[v].rescore) {
      return pool_error(": needs the learned score (rescore) in every variant; variants[" +
                        std::to_string(v) + "] has none");
    }
    if (!cfg.variants[v].pool_model.empty() || cfg.variants[v].refine() ||
        !cfg.variants[v].rank_model.empty()) {
      return runtime::make_error(Status::kInvalidArgument,
                                 field("variants[") + std::to_string(v) +
                                     "]: a variant has no pool model, box refinement or ranking "
                                     "of its own");
    }
  }
  if (cfg.variant_support != 0.0f) {
    return pool_error(": replaces the agreement term: variant_support must be 0, got " +
                      std::to_string(cfg.variant_support));
  }
  const int members = 1 + static_cast<int>(cfg.variants.size());
  const int expected = pool_model_feature_count(members, cfg.refine());
  if (m.features != expected) {
    return pool_error(".features: expected " + std::to_string(expected) + " (" +
                      std::to_string(kPoolBaseFeatures) + " + " + std::to_string(members) +
                      " pool members" +
                      (cfg.refine() ? " + " + std::to_string(kMovedFeatures) + " of the moved box"
                                    : std::string()) +
                      "), got " + std::to_string(m.features));
  }
  return check_trees(m, "pool_model");
}

// The learned ranking: none, or one ensemble over kRankFeatures on top of a pool model.
runtime::Result check_rank_model(const LocalizeConfig& cfg) {
  const PoolModel& m = cfg.rank_model;
  if (m.empty()) {
    if (!m.nodes.empty()) return tree_error("rank_model", ".nodes: nodes without trees");
    return {};
  }
  if (cfg.pool_model.empty()) return tree_error("rank_model", ": needs the pool model");
  if (m.features != kRankFeatures) {
    return tree_error("rank_model", ".features: expected " + std::to_string(kRankFeatures) +
                                        " ranking features, got " + std::to_string(m.features));
  }
  return check_trees(m, "rank_model");
}

// The box refinement: none, or stages of four ensembles over refine_feature_count() features
// on top of a pool model.
runtime::Result check_refine_model(const LocalizeConfig& cfg) {
  const std::size_t n = cfg.refine_model.size();
  if (n == 0) return {};
  if (n % 4 != 0 || n > 4 * static_cast<std::size_t>(kMaxRefineStages)) {
    return tree_error("refine_model",
                      ": expected 4 ensembles (left, top, right, bottom) per "
                      "stage, at most " +
                          std::to_string(kMaxRefineStages) + " stages, got " + std::to_string(n) +
                          " ensembles");
  }
  if (cfg.pool_model.empty()) return tree_error("refine_model", ": needs the pool model");
  const int nf = refine_feature_count(1 + static_cast<int>(cfg.variants.size()));
  for (std::size_t e = 0; e < n; ++e) {
    const std::string name = "refine_model[" + std::to_string(e) + "]";
    const PoolModel& m = cfg.refine_model[e];
    if (m.empty()) return tree_error(name, ": expected a tree ensemble, got none");
    if (m.features != nf) {
      return tree_error(name, ".features: expected " + std::to_string(nf) + " (pool features + " +
                                  std::to_string(kEdgeFeatures) + " edge features), got " +
                                  std::to_string(m.features));
    }
    if (auto r = check_trees(m, name); !r) return r;
  }
  return {};
}

}  // namespace

runtime::Expected<Localizer> Localizer::configure(const LocalizeConfig& cfg, int map_size,
                                                  int max_detections) {
  if (map_size < 1 || map_size > 4096) {
    return runtime::make_error(
        Status::kInvalidArgument,
        "Localizer: map_size: expected [1, 4096], got " + std::to_string(map_size));
  }
  if (max_detections < 1) {
    return runtime::make_error(
        Status::kInvalidArgument,
        "Localizer: max_detections: expected >= 1, got " + std::to_string(max_detections));
  }
  if (cfg.table_filter_radius < 0 || cfg.table_filter_radius > 32) {
    return range_error("table_filter_radius", cfg.table_filter_radius, "[0, 32]");
  }
  if (cfg.table_filter_border != FilterBorder::kValidMean &&
      cfg.table_filter_border != FilterBorder::kZero) {
    return range_error("table_filter_border", static_cast<int>(cfg.table_filter_border),
                       "{kValidMean, kZero}");
  }
  if (!in01(cfg.table_threshold))
    return range_error("table_threshold", cfg.table_threshold, "[0, 1]");
  if (!in01(cfg.anomaly_threshold)) {
    return range_error("anomaly_threshold", cfg.anomaly_threshold, "[0, 1]");
  }
  if (!(std::isfinite(cfg.recon_scale) && cfg.recon_scale > 0.0f)) {
    return range_error("recon_scale", cfg.recon_scale, "(0, inf)");
  }
  for (float w : cfg.recon_channel_weight) {
    if (!(std::isfinite(w) && w >= 0.0f)) {
      return range_error("recon_channel_weight", w, "[0, inf)");
    }
  }
  if (!in01(cfg.recon_threshold))
    return range_error("recon_threshold", cfg.recon_threshold, "[0, 1]");
  if (cfg.connectivity != 4 && cfg.connectivity != 8) {
    return range_error("connectivity", cfg.connectivity, "{4, 8}");
  }
  if (cfg.min_area < 1) return range_error("min_area", cfg.min_area, "[1, inf)");
  if (cfg.max_components < 1 || cfg.max_components > 4096) {
    return range_error("max_components", cfg.max_components, "[1, 4096]");
  }
  if (!in01(cfg.merge_iou)) return range_error("merge_iou", cfg.merge_iou, "[0, 1]");
  if (!in01(cfg.multi_intersect_frac)) {
    return range_error("multi_intersect_frac", cfg.multi_intersect_frac, "[0, 1]");
  }
  if (cfg.multi_intersect_count < 1) {
    return range_error("multi_intersect_count", cfg.multi_intersect_count, "[1, inf)");
  }
  if (!in01(cfg.score_floor)) return range_error("score_floor", cfg.score_floor, "[0, 1]");
  if (!(std::isfinite(cfg.min_score) && cfg.min_score >= 0.0f)) {
    return range_error("min_score", cfg.min_score, "[0, inf)");
  }
  if (cfg.split_depth < 0 || cfg.split_depth > 64) {
    return range_error("split_depth", cfg.split_depth, "[0, 64]");
  }
  if (!in01(cfg.score_mix)) return range_error("score_mix", cfg.score_mix, "[0, 1]");
  if (cfg.split_rise < 0 || cfg.split_rise > 64) {
    return range_error("split_rise", cfg.split_rise, "[0, 64]");
  }
  if (cfg.mae_shifts < 1 || cfg.mae_shifts > 16) {
    return range_error("mae_shifts", cfg.mae_shifts, "[1, 16]");
  }
  if (!(std::isfinite(cfg.mae_zoom) && cfg.mae_zoom >= 1.0f && cfg.mae_zoom <= 4.0f)) {
    return range_error("mae_zoom", cfg.mae_zoom, "[1, 4]");
  }
  if (!in01(cfg.variant_iou)) return range_error("variant_iou", cfg.variant_iou, "[0, 1]");
  if (!in01(cfg.variant_support_iou)) {
    return range_error("variant_support_iou", cfg.variant_support_iou, "[0, 1]");
  }
  if (!(std::isfinite(cfg.variant_soft) && cfg.variant_soft >= 0.0f && cfg.variant_soft <= 16.0f)) {
    return range_error("variant_soft", cfg.variant_soft, "[0, 16]");
  }
  if (!(std::isfinite(cfg.variant_support) && cfg.variant_support >= 0.0f &&
        cfg.variant_support <= 100.0f)) {
    return range_error("variant_support", cfg.variant_support, "[0, 100]");
  }
  if (cfg.variants.size() > static_cast<std::size_t>(kMaxVariants)) {
    return range_error("variants (count)", static_cast<double>(cfg.variants.size()), "[0, 32]");
  }
  if (!std::isfinite(cfg.rescore_bias))
    return range_error("rescore_bias", cfg.rescore_bias, "finite");
  for (int k = 0; k < kRescoreFeatures; ++k) {
    if (!std::isfinite(cfg.rescore_weight[k])) {
      const std::string name = std::string("rescore_weight.") + kRescoreFeatureNames[k];
      return range_error(name.c_str(), cfg.rescore_weight[k], "finite");
    }
  }

  if (auto r = check_pool_model(cfg); !r) return r.error();
  if (auto r = check_refine_model(cfg); !r) return r.error();
  if (auto r = check_rank_model(cfg); !r) return r.error();

  Localizer l;
  l.cfg_ = cfg;
  l.size_ = map_size;
  l.max_det_ = max_detections;
  const std::size_t n = static_cast<std::size_t>(map_size) * map_size;
  l.table_prob_.assign(n, 0.0f);
  l.table_filt_.assign(n, 0.0f);
  l.anom_prob_.assign(n, 0.0f);
  l.recon_score_.assign(n, 0.0f);
  l.prefix_.assign(static_cast<std::size_t>(map_size) * (map_size + 1), 0.0);
  l.table_mask_.assign(n, 0);
  l.anom_mask_.assign(n, 0);
  l.recon_mask_.assign(n, 0);
  const std::size_t mc = static_cast<std::size_t>(cfg.max_components);
  for (int t = 0; t < 2; ++t) {
    l.labels_[t].assign(n, -1);
    l.comps_[t].assign(mc, Component{});
    l.best_iou_[t].assign(mc, 0.0f);
  }
  l.queue_.assign(n, 0);
  l.values_.assign(n, 0.0f);
  if (cfg.split_depth > 0) {
    l.dist_.assign(n, 0);
    l.part_.assign(n, -1);
    l.queue2_.assign(n, 0);
    l.part_start_.assign(mc + 1, 0);
    l.core_peak_.assign(n, 0);
  }
  if (cfg.use_mask_iou) l.inter_.assign(mc * mc, 0);
  l.cands_.assign(2 * mc, Cand{});
  l.drop_.assign(2 * mc, 0);
  l.boxes_.assign(2 * mc, Box{});
  if (cfg.rescore) {
    l.step_features_.assign(2 * mc * kRescoreFeatures, 0.0f);
    l.order_.assign(2 * mc, 0);
    l.box_copy_.assign(2 * mc, Box{});
  }
  for (std::size_t v = 0; v < cfg.variants.size(); ++v) {
    const LocalizeConfig& vc = cfg.variants[v];
    const std::string at = field("variants[") + std::to_string(v) + "]";
    if (!vc.variants.empty()) {
      return runtime::make_error(Status::kInvalidArgument,
                                 at + ".variants: a variant has no variants of its own");
    }
    if (vc.mae_shifts != cfg.mae_shifts || vc.mae_zoom != cfg.mae_zoom) {
      char msg[256];
      std::snprintf(msg, sizeof(msg),
                    ": mae_shifts / mae_zoom: expected the configuration's %d / %g, got %d / %g "
                    "(variants are tuned on its maps: turn them off to change these)",
                    cfg.mae_shifts, static_cast<double>(cfg.mae_zoom), vc.mae_shifts,
                    static_cast<double>(vc.mae_zoom));
      return runtime::make_error(Status::kInvalidArgument, at + msg);
    }
    auto member = configure(vc, map_size, max_detections);
    if (!member) {
      return runtime::make_error(member.error().code, at + ": " + member.error().message);
    }
    l.variants_.push_back(std::move(*member));
  }
  l.anom_sig_.assign(n, 0.0f);
  l.recon_l1_.assign(n, 0.0f);
  l.sat_.assign(3 * l.sat_stride(), 0.0);
  // A variant reads this configuration's sigmoid, and its error and tables when the channel
  // weights are the same (run_steps' sharing): it does not need its own.
  for (Localizer& v : l.variants_) {
    std::vector<float>().swap(v.anom_sig_);
    const float* vw = v.cfg_.recon_channel_weight;
    if (std::equal(vw, vw + 3, cfg.recon_channel_weight)) {
      std::vector<float>().swap(v.recon_l1_);
      std::vector<double>().swap(v.sat_);
    }
  }
  if (!cfg.variants.empty() || !cfg.pool_model.empty()) {
    l.pooled_.assign((1 + cfg.variants.size()) * static_cast<std::size_t>(max_detections), Box{});
    l.pooled_member_.assign(l.pooled_.size(), 0);
  }
  if (!cfg.pool_model.empty()) {
    l.pooled_features_.assign(l.pooled_.size() * kRescoreFeatures, 0.0f);
    l.pool_features_.assign(l.pooled_.size() * static_cast<std::size_t>(pool_feature_count(
                                                   1 + static_cast<int>(cfg.variants.size()))),
                            0.0f);
  }
  if (cfg.refine()) {
    l.refine_row_.assign(static_cast<std::size_t>(cfg.pool_model.features), 0.0f);
  }
  if (!cfg.rank_model.empty()) l.rank_rows_.assign(l.pooled_.size() * kRankFeatures, 0.0f);
  return l;
}

int Localizer::dropped_components() const noexcept {
  int d = dropped_;
  for (const Localizer& v : variants_) d += v.dropped_;
  return d;
}

namespace {
constexpr std::int32_t kUnseen = -1, kVisiting = -2, kRejected = -3;
constexpr int kDx[8] = {1, -1, 0, 0, 1, -1, 1, -1};
constexpr int kDy[8] = {0, 0, 1, -1, 1, -1, -1, 1};
}  // namespace

void Localizer::emit(int type, const std::int32_t* pixels, int area, const float* score,
                     std::int32_t* labels) noexcept {
  std::int32_t id = kRejected;
  if (area >= cfg_.min_area) {
    if (n_comps_[type] < cfg_.max_components) {
      id = n_comps_[type]++;
    } else {
      ++dropped_;
    }
  }
  for (int i = 0; i < area; ++i) labels[pixels[i]] = id;
  if (id < 0) return;
  const int s = size_;
  int x0 = s, y0 = s, x1 = -1, y1 = -1;
  for (int i = 0; i < area; ++i) {
    const int px = pixels[i] % s, py = pixels[i] / s;
    x0 = std::min(x0, px), x1 = std::max(x1, px);
    y0 = std::min(y0, py), y1 = std::max(y1, py);
    values_[i] = score[pixels[i]];
  }
  Component& c = comps_[type][id];
  c.x0 = x0, c.y0 = y0, c.x1 = x1 + 1, c.y1 = y1 + 1;
  c.area = area;
  c.score = localize_detail::lower_half_mean(values_.data(), area);
  if (cfg_.score_mix > 0.0f) {
    const float* cross = type == 0 ? recon_score_.data() : anom_prob_.data();
    double sum = 0.0;
    for (int i = 0; i < area; ++i) sum += cross[pixels[i]];
    const float mean = static_cast<float>(sum / area);
    c.score = (1.0f - cfg_.score_mix) * c.score + cfg_.score_mix * mean;
  }
}

int Localizer::split_cores(int area, int x0, int y0, int x1, int y1,
                           const std::int32_t* labels) noexcept {
  const int s = size_;
  const std::int32_t* pix = queue_.data();
  std::int32_t* d = dist_.data();
  std::int32_t* part = part_.data();
  // Chamfer distance (3 per axis step, 4 per diagonal) to the nearest pixel outside the
  // component; everything outside the bounding box (and the map) is outside.
  auto in = [&](int x, int y) {
    return x >= x0 && x <= x1 && y >= y0 && y <= y1 && labels[y * s + x] == kVisiting;
  };
  auto at = [&](int x, int y) { return in(x, y) ? d[y * s + x] : 0; };
  constexpr std::int32_t kFar = 1 << 28;
  for (int i = 0; i < area; ++i) d[pix[i]] = kFar, part[pix[i]] = -1;
  for (int y = y0; y <= y1; ++y) {
    for (int x = x0; x <= x1; ++x) {
      if (!in(x, y)) continue;
      std::int32_t& v = d[y * s + x];
      v = std::min(
          {v, at(x - 1, y) + 3, at(x, y - 1) + 3, at(x - 1, y - 1) + 4, at(x + 1, y - 1) + 4});
    }
  }
  for (int y = y1; y >= y0; --y) {
    for (int x = x1; x >= x0; --x) {
      if (!in(x, y)) continue;
      std::int32_t& v = d[y * s + x];
      v = std::min(
          {v, at(x + 1, y) + 3, at(x, y + 1) + 3, at(x + 1, y + 1) + 4, at(x - 1, y + 1) + 4});
    }
  }
  // Cores: connected sets of pixels with distance >= split_depth, labelled in the component's
  // BFS order; their pixels end up in queue2_[0, tail) as the sources of the geodesic BFS.
  const std::int32_t deep = 3 * cfg_.split_depth;
  const int nn = cfg_.connectivity;
  std::int32_t* q = queue2_.data();
  int tail = 0, cores = 0;
  for (int i = 0; i < area; ++i) {
    const int p0 = pix[i];
    if (d[p0] < deep || part[p0] >= 0) continue;
    int head = tail;
    q[tail++] = p0;
    part[p0] = cores;
    std::int32_t peak = 0;
    while (head < tail) {
      const int p = q[head++];
      peak = std::max(peak, d[p]);
      const int px = p % s, py = p / s;
      for (int k = 0; k < nn; ++k) {
        const int qx = px + kDx[k], qy = py + kDy[k];
        if (!in(qx, qy)) continue;
        const int r = qy * s + qx;
        if (d[r] >= deep && part[r] < 0) part[r] = cores, q[tail++] = r;
      }
    }
    core_peak_[cores++] = peak;
  }
  if (cores < 2) return cores;
  // Cores that do not rise split_rise above the cut are no seeds; the others are renumbered.
  if (cfg_.split_rise > 0) {
    const std::int32_t high = deep + 3 * cfg_.split_rise;
    int seeds = 0;
    for (int k = 0; k < cores; ++k) core_peak_[k] = core_peak_[k] >= high ? seeds++ : -1;
    if (seeds < 2) return seeds;
    int kept = 0;
    for (int i = 0; i < tail; ++i) {
      const int p = q[i];
      part[p] = core_peak_[part[p]];
      if (part[p] >= 0) q[kept++] = p;
    }
    tail = kept;
    cores = seeds;
  }
  // Geodesic Voronoi: a multi-source BFS from every core pixel over the component.
  for (int head = 0; head < tail;) {
    const int p = q[head++];
    const int px = p % s, py = p / s;
    for (int k = 0; k < nn; ++k) {
      const int qx = px + kDx[k], qy = py + kDy[k];
      if (!in(qx, qy)) continue;
      const int r = qy * s + qx;
      if (part[r] < 0) part[r] = part[p], q[tail++] = r;
    }
  }
  return cores;
}

void Localizer::components(int type, const std::uint8_t* mask, const float* score) noexcept {
  const int s = size_;
  std::int32_t* labels = labels_[type].data();
  std::int32_t* queue = queue_.data();
  std::fill(labels, labels + static_cast<std::size_t>(s) * s, kUnseen);
  n_comps_[type] = 0;
  const int nn = cfg_.connectivity;
  for (int p0 = 0; p0 < s * s; ++p0) {
    if (!mask[p0] || labels[p0] != kUnseen) continue;
    int head = 0, tail = 0;
    queue[tail++] = p0;
    labels[p0] = kVisiting;
    int x0 = s, y0 = s, x1 = -1, y1 = -1;
    while (head < tail) {
      const int p = queue[head++];
      const int px = p % s, py = p / s;
      x0 = std::min(x0, px), x1 = std::max(x1, px);
      y0 = std::min(y0, py), y1 = std::max(y1, py);
      for (int k = 0; k < nn; ++k) {
        const int qx = px + kDx[k], qy = py + kDy[k];
        if (qx < 0 || qy < 0 || qx >= s || qy >= s) continue;
        const int q = qy * s + qx;
        if (mask[q] && labels[q] == kUnseen) {
          labels[q] = kVisiting;
          queue[tail++] = q;
        }
      }
    }
    const int area = tail;
    const int cores = cfg_.split_depth > 0 && area >= cfg_.min_area
                          ? split_cores(area, x0, y0, x1, y1, labels)
                          : 0;
    if (cores < 2 || cores > cfg_.max_components) {
      emit(type, queue, area, score, labels);
      continue;
    }
    // Group the pixels by part (counting sort, stable in BFS order), then emit part by part.
    // start[k] is part k's fill cursor; after the fill it is where part k ends.
    std::int32_t* start = part_start_.data();
    std::fill_n(start, cores + 1, 0);
    const std::int32_t* part = part_.data();
    for (int i = 0; i < area; ++i) ++start[part[queue[i]] + 1];
    for (int k = 0; k < cores; ++k) start[k + 1] += start[k];
    std::int32_t* grouped = queue2_.data();
    for (int i = 0; i < area; ++i) grouped[start[part[queue[i]]]++] = queue[i];
    for (int k = 0, begin = 0; k < cores; begin = start[k++]) {
      emit(type, grouped + begin, start[k] - begin, score, labels);
    }
  }
}

int Localizer::run(const float* mae_out, const float* mae_in, int frame_w, int frame_h,
                   Box* out) noexcept {
  if (frame_w <= 0 || frame_h <= 0) return -1;
  const int nb = run_steps(mae_out, mae_in, frame_w, frame_h, nullptr);
  const bool pool_model = !cfg_.pool_model.empty();
  if (variants_.empty() && !pool_model) {
    const int count = std::min(nb, max_det_);
    std::copy_n(boxes_.data(), count, out);
    return count;
  }
  // 12: pool this configuration's boxes with its variants', then one NMS.
  int n = 0;
  auto add = [&](const Localizer& m, int count, std::uint8_t index) {
    std::copy_n(m.boxes_.data(), count, pooled_.data() + n);
    std::fill_n(pooled_member_.data() + n, count, index);
    for (int r = 0; pool_model && r < count; ++r) {
      std::copy_n(
          m.step_features_.data() + static_cast<std::size_t>(m.order_[r]) * kRescoreFeatures,
          kRescoreFeatures,
          pooled_features_.data() + static_cast<std::size_t>(n + r) * kRescoreFeatures);
    }
    n += count;
  };
  add(*this, std::min(nb, max_det_), 0);
  for (std::size_t m = 0; m < variants_.size(); ++m) {
    Localizer& v = variants_[m];
    const int nv = std::min(v.run_steps(mae_out, mae_in, frame_w, frame_h, this), max_det_);
    add(v, nv, static_cast<std::uint8_t>(m + 1));
  }
  if (pool_model) {
    const int members = static_cast<int>(variants_.size()) + 1;
    localize_detail::pool_features(pooled_.data(), pooled_member_.data(), pooled_features_.data(),
                                   n, members, static_cast<float>(frame_w),
                                   static_cast<float>(frame_h), pool_features_.data());
    const std::size_t nf = static_cast<std::size_t>(pool_feature_count(members));
    if (!cfg_.refine()) {
      for (int i = 0; i < n; ++i) {
        pooled_[i].score = localize_detail::pool_model_score(
            cfg_.pool_model, pool_features_.data() + static_cast<std::size_t>(i) * nf);
      }
    } else {
      // Each box moves stage after stage, then the pool model scores the moved box.
      const float fw = static_cast<float>(frame_w), fh = static_cast<float>(frame_h);
      const float inv_sr = 1.0f / cfg_.recon_scale;
      float* row = refine_row_.data();
      for (int i = 0; i < n; ++i) {
        Box& b = pooled_[i];
        const Box pooled = b;
        std::copy_n(pool_features_.data() + static_cast<std::size_t>(i) * nf, nf, row);
        for (std::size_t st = 0; st < cfg_.refine_model.size(); st += 4) {
          localize_detail::edge_features(sat_.data(), sat_stride(), size_, b, fw, fh, inv_sr,
                                         row + nf);
          float shift[4];
          for (std::size_t e = 0; e < 4; ++e)
            shift[e] = localize_detail::tree_margin(cfg_.refine_model[st + e], row);
          localize_detail::shift_edges(shift, fw, fh, &b);
        }
        localize_detail::edge_features(sat_.data(), sat_stride(), size_, b, fw, fh, inv_sr,
                                       row + nf);
        localize_detail::moved_shifts(pooled, b, row + nf + kEdgeFeatures);
        b.score = localize_detail::pool_model_score(cfg_.pool_model, row);
      }
    }
    if (!cfg_.rank_model.empty()) {
      // Every box's ranking row reads every box's pool-model score: all rows first.
      localize_detail::rank_features(pooled_.data(), n, static_cast<float>(frame_w),
                                     static_cast<float>(frame_h), rank_rows_.data());
      for (int i = 0; i < n; ++i) {
        pooled_[i].score = localize_detail::pool_model_score(
            cfg_.rank_model, rank_rows_.data() + static_cast<std::size_t>(i) * kRankFeatures);
      }
    }
  } else if (cfg_.variant_support > 0.0f) {
    localize_detail::pool_support(pooled_.data(), pooled_member_.data(), n,
                                  static_cast<int>(variants_.size()) + 1, cfg_.variant_support_iou,
                                  cfg_.variant_support);
  }
  const int count = localize_detail::pool_nms(pooled_.data(), n, cfg_.variant_iou, max_det_,
                                              cfg_.min_score, cfg_.variant_soft);
  std::copy_n(pooled_.data(), count, out);
  return count;
}

int Localizer::run_steps(const float* mae_out, const float* mae_in, int frame_w, int frame_h,
                         const Localizer* shared) noexcept {
  const int s = size_;
  const std::size_t n = static_cast<std::size_t>(s) * s;
  const float* rec = mae_out;
  const float* table_logit = mae_out + 3 * n;
  const float* anom_logit = mae_out + 4 * n;
  // A variant (shared = its configuration's Localizer, which ran first) reuses what does not
  // depend on its own thresholds: the filtered table probability when its filter is the same,
  // the anomaly sigmoid and the weighted reconstruction error. Same values, computed once.
  const bool share_filter = shared != nullptr &&
                            shared->cfg_.table_filter_radius == cfg_.table_filter_radius &&
                            shared->cfg_.table_filter_border == cfg_.table_filter_border;
  const float* w = cfg_.recon_channel_weight;
  const bool share_error =
      shared != nullptr && std::equal(w, w + 3, shared->cfg_.recon_channel_weight);

  // 1-2: table probability, circular mean filter, threshold.
  const float* filt = table_filt_.data();
  if (share_filter) {
    filt = shared->table_filt_.data();
  } else {
    for (std::size_t i = 0; i < n; ++i) table_prob_[i] = 1.0f / (1.0f + std::exp(-table_logit[i]));
    localize_detail::circular_mean_filter(table_prob_.data(), s, cfg_.table_filter_radius,
                                          cfg_.table_filter_border, prefix_.data(),
                                          table_filt_.data());
  }
  for (std::size_t i = 0; i < n; ++i) table_mask_[i] = filt[i] > cfg_.table_threshold;

  // 3-4: masked anomaly probability and reconstruction error score.
  const float inv_sr = 1.0f / cfg_.recon_scale;
  // The anomaly sigmoid and the error are computed on every pixel: the box context (step 10)
  // reads them off the table too.
  const float* sig = shared != nullptr ? shared->anom_sig_.data() : anom_sig_.data();
  const float* err = share_error ? shared->recon_l1_.data() : recon_l1_.data();
  for (std::size_t i = 0; i < n; ++i) {
    const bool t = table_mask_[i] != 0;
    if (shared == nullptr) anom_sig_[i] = 1.0f / (1.0f + std::exp(-anom_logit[i]));
    const float pa = t ? sig[i] : 0.0f;
    anom_prob_[i] = pa;
    anom_mask_[i] = pa > cfg_.anomaly_threshold;
    if (!share_error) {
      recon_l1_[i] = w[0] * std::fabs(rec[i] - mae_in[i]) +
                     w[1] * std::fabs(rec[n + i] - mae_in[n + i]) +
                     w[2] * std::fabs(rec[2 * n + i] - mae_in[2 * n + i]);
    }
    const float sr = t ? std::min(err[i] * inv_sr, 1.0f) : 0.0f;
    recon_score_[i] = sr;
    recon_mask_[i] = sr > cfg_.recon_threshold;
  }
  // Summed-area tables for the box context (shared when the error is).
  const double* sat = share_error ? shared->sat_.data() : sat_.data();
  if (!share_error) {
    const float* tp = share_filter ? shared->table_prob_.data() : table_prob_.data();
    localize_detail::summed_area(sig, s, sat_.data());
    localize_detail::summed_area(recon_l1_.data(), s, sat_.data() + sat_stride());
    localize_detail::summed_area(tp, s, sat_.data() + 2 * sat_stride());
  }

  // 5-6: components and their lower-half scores.
  dropped_ = 0;
  components(0, anom_mask_.data(), anom_prob_.data());
  components(1, recon_mask_.data(), recon_score_.data());
  const int na = n_comps_[0], nr = n_comps_[1];
  const Component* ca = comps_[0].data();
  const Component* cr = comps_[1].data();

  // Best IoU of every component with the other type (for step 9).
  const int mc = cfg_.max_components;
  if (cfg_.use_mask_iou) {
    for (int a = 0; a < na; ++a)
      std::fill_n(inter_.data() + static_cast<std::size_t>(a) * mc, nr, 0);
    const std::int32_t* la = labels_[0].data();
    const std::int32_t* lr = labels_[1].data();
    for (std::size_t i = 0; i < n; ++i) {
      if (la[i] >= 0 && lr[i] >= 0) ++inter_[static_cast<std::size_t>(la[i]) * mc + lr[i]];
    }
  }
  std::fill_n(best_iou_[0].data(), na, 0.0f);
  std::fill_n(best_iou_[1].data(), nr, 0.0f);
  for (int a = 0; a < na; ++a) {
    for (int r = 0; r < nr; ++r) {
      float iou;
      if (cfg_.use_mask_iou) {
        const int in = inter_[static_cast<std::size_t>(a) * mc + r];
        iou = in > 0 ? static_cast<float>(in) / static_cast<float>(ca[a].area + cr[r].area - in)
                     : 0.0f;
      } else {
        iou = localize_detail::box_iou(ca[a], cr[r]);
      }
      best_iou_[0][a] = std::max(best_iou_[0][a], iou);
      best_iou_[1][r] = std::max(best_iou_[1][r], iou);
    }
  }

  // 7: greedy NMS over the union.
  int nc = 0;
  for (int a = 0; a < na; ++a) cands_[nc++] = Cand{0, a, ca[a].score, true, false};
  for (int r = 0; r < nr; ++r) cands_[nc++] = Cand{1, r, cr[r].score, true, false};
  auto order = [](const Cand& x, const Cand& y) {
    if (x.score != y.score) return x.score > y.score;
    if (x.type != y.type) return x.type < y.type;
    return x.index < y.index;
  };
  std::sort(cands_.begin(), cands_.begin() + nc, order);
  auto comp = [&](const Cand& c) -> const Component& { return comps_[c.type][c.index]; };
  for (int i = 0; i < nc; ++i) {
    if (!cands_[i].alive) continue;
    for (int j = i + 1; j < nc; ++j) {
      if (!cands_[j].alive) continue;
      if (localize_detail::box_iou(comp(cands_[i]), comp(cands_[j])) > cfg_.merge_iou) {
        cands_[j].alive = false;
        if (cands_[j].type != cands_[i].type) cands_[i].merged = true;
      }
    }
  }

  // 8: multi-intersect filter among the survivors (flags first, then applied).
  for (int i = 0; i < nc; ++i) {
    drop_[i] = 0;
    if (!cands_[i].alive) continue;
    int hits = 0;
    for (int j = 0; j < nc; ++j) {
      if (!cands_[j].alive || cands_[j].type == cands_[i].type) continue;
      if (localize_detail::box_intersect_over_min(comp(cands_[i]), comp(cands_[j])) >
          cfg_.multi_intersect_frac) {
        ++hits;
      }
    }
    drop_[i] = hits >= cfg_.multi_intersect_count;
  }
  for (int i = 0; i < nc; ++i) {
    if (drop_[i]) cands_[i].alive = false;
  }

  // 9: score adjustment.
  for (int i = 0; i < nc; ++i) {
    Cand& c = cands_[i];
    if (!c.alive) continue;
    c.score *= std::max(cfg_.score_floor, best_iou_[c.type][c.index]);
    if (!cfg_.rescore && c.score < cfg_.min_score) c.alive = false;  // else after step 11
  }
  std::sort(cands_.begin(), cands_.begin() + nc, order);

  // 10: map to frame pixels.
  const float sx = static_cast<float>(frame_w) / static_cast<float>(s);
  const float sy = static_cast<float>(frame_h) / static_cast<float>(s);
  const float fw = static_cast<float>(frame_w), fh = static_cast<float>(frame_h);
  int nb = 0;
  for (int i = 0; i < nc; ++i) {
    const Cand& c = cands_[i];
    if (!c.alive) continue;
    const Component& k = comp(c);
    const float bx0 = std::clamp(static_cast<float>(k.x0) * sx, 0.0f, fw);
    const float bx1 = std::clamp(static_cast<float>(k.x1) * sx, 0.0f, fw);
    const float by0 = std::clamp(static_cast<float>(k.y0) * sy, 0.0f, fh);
    const float by1 = std::clamp(static_cast<float>(k.y1) * sy, 0.0f, fh);
    Box& b = boxes_[nb++];
    b.x = bx0, b.y = by0, b.w = bx1 - bx0, b.h = by1 - by0;
    b.score = c.score;
    b.source = c.merged ? BoxSource::kMerged : (c.type == 0 ? BoxSource::kMask : BoxSource::kRecon);
    b.fill =
        static_cast<float>(k.area) / static_cast<float>(std::max(1, (k.x1 - k.x0) * (k.y1 - k.y0)));
    localize_detail::box_context(sat, sat_stride(), s, k.x0, k.y0, k.x1, k.y1, inv_sr, &b);
  }

  // 11: learned score over the features of all survivors, then a stable re-sort (insertion
  // sort: n is small, and std::stable_sort may allocate).
  if (cfg_.rescore) {
    // The features read the step-9 scores of the other boxes, so the new scores go to the
    // candidates' slots first (cands_ is no longer needed).
    constexpr std::size_t K = kRescoreFeatures;
    for (int i = 0; i < nb; ++i) {
      float* f = step_features_.data() + static_cast<std::size_t>(i) * K;
      localize_detail::rescore_features(boxes_.data(), nb, i, fw, fh, f);
      cands_[i].score = localize_detail::rescore_score(cfg_.rescore_weight, cfg_.rescore_bias, f);
    }
    // min_score applies to the final score; the survivors are ordered by it, stable (insertion
    // sort of their indices, as sort_by_score does; order_ keeps the map to their features).
    int kept = 0;
    for (int i = 0; i < nb; ++i) {
      if (cands_[i].score < cfg_.min_score) continue;
      const float sc = cands_[i].score;
      int j = kept++;
      for (; j > 0 && cands_[order_[j - 1]].score < sc; --j) order_[j] = order_[j - 1];
      order_[j] = i;
    }
    std::copy_n(boxes_.data(), nb, box_copy_.data());
    for (int r = 0; r < kept; ++r) {
      const std::size_t i = static_cast<std::size_t>(order_[r]);
      boxes_[r] = box_copy_[i];
      boxes_[r].score = cands_[i].score;
    }
    nb = kept;
  }
  return nb;
}

}  // namespace anomnovic::component
