// Tests of anomaly localization (localize.hpp) and crop extraction (crops.hpp) on small hand-made
// maps and images with known answers, plus PIL-exact resize against the open_clip fixtures.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <random>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/component/crops.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize.hpp"
#include "anomnovic/runtime/npy.hpp"

namespace anomnovic::component {
namespace {

namespace fs = std::filesystem;
namespace ld = localize_detail;

// MAE maps for an S x S grid: table everywhere (logit +10), no anomaly (logit -10), perfect
// reconstruction (all zeros, input zeros).
struct Maps {
  explicit Maps(int s)
      : size(s), out(5 * static_cast<std::size_t>(s) * s, 0.0f), in(3 * plane(), 0.0f) {
    fill(3, 0, 0, s, s, 10.0f);
    fill(4, 0, 0, s, s, -10.0f);
  }
  std::size_t plane() const { return static_cast<std::size_t>(size) * size; }
  float& at(int c, int x, int y) {
    return out[c * plane() + static_cast<std::size_t>(y) * size + x];
  }
  void fill(int c, int x0, int y0, int x1, int y1, float v) {
    for (int y = y0; y < y1; ++y)
      for (int x = x0; x < x1; ++x) at(c, x, y) = v;
  }
  void anomaly(int x0, int y0, int x1, int y1, float logit = 10.0f) {
    fill(4, x0, y0, x1, y1, logit);
  }
  // Anomalous disc (x - cx)^2 + (y - cy)^2 <= r^2.
  void disc(int cx, int cy, int r) {
    for (int y = cy - r; y <= cy + r; ++y)
      for (int x = cx - r; x <= cx + r; ++x)
        if ((x - cx) * (x - cx) + (y - cy) * (y - cy) <= r * r) at(4, x, y) = 10.0f;
  }
  // Reconstruction error: channel 0 differs from the (zero) input by `err`.
  void recon(int x0, int y0, int x1, int y1, float err) { fill(0, x0, y0, x1, y1, err); }
  int size;
  std::vector<float> out, in;
};

constexpr float kSig10 = 0.9999546f;  // sigmoid(10)

LocalizeConfig small_config() {
  LocalizeConfig c;
  c.min_area = 4;
  return c;
}

Box box(float x, float y, float w, float h, float score) {
  Box b;
  b.x = x, b.y = y, b.w = w, b.h = h, b.score = score;
  return b;
}

Localizer make(const LocalizeConfig& cfg, int s, int max_det = 16) {
  auto l = Localizer::configure(cfg, s, max_det);
  EXPECT_TRUE(l) << (l ? "" : l.error().message);
  return std::move(l).value();
}

// --- building blocks -------------------------------------------------------------------------

TEST(LocalizeFilter, DiscTapCounts) {
  EXPECT_EQ(ld::disc_tap_count(0), 1);
  EXPECT_EQ(ld::disc_tap_count(1), 5);
  EXPECT_EQ(ld::disc_tap_count(4), 49);  // rows of 1, 5, 7, 7, 9, 7, 7, 5, 1 taps
}

TEST(LocalizeFilter, ImpulseSpreadsOverTheDisc) {
  const int s = 12;
  std::vector<float> in(s * s, 0.0f), out(s * s);
  std::vector<double> prefix(s * (s + 1));
  in[5 * s + 5] = 1.0f;
  ld::circular_mean_filter(in.data(), s, 4, FilterBorder::kValidMean, prefix.data(), out.data());
  for (int y = 0; y < s; ++y) {
    for (int x = 0; x < s; ++x) {
      const int d2 = (x - 5) * (x - 5) + (y - 5) * (y - 5);
      // Pixels whose whole disc lies inside the map divide by 49; all of them here that can see
      // the impulse are at distance <= 4 from (5,5); border pixels divide by fewer taps.
      if (d2 > 16) {
        EXPECT_EQ(out[y * s + x], 0.0f) << x << "," << y;
      } else if (x >= 4 && y >= 4 && x <= s - 5 && y <= s - 5) {
        EXPECT_NEAR(out[y * s + x], 1.0f / 49.0f, 1e-7f) << x << "," << y;  // float rounding
      } else {
        EXPECT_GT(out[y * s + x], 1.0f / 49.0f) << x << "," << y;
      }
    }
  }
}

TEST(LocalizeFilter, CornerBorderModes) {
  const int s = 12;
  std::vector<float> in(s * s, 0.0f), out(s * s);
  std::vector<double> prefix(s * (s + 1));
  in[0] = 1.0f;
  // From the corner the disc keeps the quarter dx, dy >= 0: rows of 5, 4, 4, 3, 1 = 17 taps.
  ld::circular_mean_filter(in.data(), s, 4, FilterBorder::kValidMean, prefix.data(), out.data());
  EXPECT_NEAR(out[0], 1.0f / 17.0f, 1e-7f);
  ld::circular_mean_filter(in.data(), s, 4, FilterBorder::kZero, prefix.data(), out.data());
  EXPECT_NEAR(out[0], 1.0f / 49.0f, 1e-7f);
}

TEST(LocalizeFilter, MatchesBruteForceOnRandomMap) {
  const int s = 23, r = 4;
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(0.0f, 1.0f);
  std::vector<float> in(s * s), out(s * s);
  std::vector<double> prefix(s * (s + 1));
  for (auto& v : in) v = u(rng);
  for (FilterBorder b : {FilterBorder::kValidMean, FilterBorder::kZero}) {
    ld::circular_mean_filter(in.data(), s, r, b, prefix.data(), out.data());
    for (int y = 0; y < s; ++y) {
      for (int x = 0; x < s; ++x) {
        double sum = 0.0;
        int n = 0;
        for (int dy = -r; dy <= r; ++dy) {
          for (int dx = -r; dx <= r; ++dx) {
            if (dx * dx + dy * dy > r * r) continue;
            const int xx = x + dx, yy = y + dy;
            if (xx < 0 || yy < 0 || xx >= s || yy >= s) continue;
            sum += in[yy * s + xx];
            ++n;
          }
        }
        const double ref = b == FilterBorder::kValidMean ? sum / n : sum / 49.0;
        // Prefix-sum differences in double, then one float rounding.
        EXPECT_NEAR(out[y * s + x], ref, 1e-6) << x << "," << y;
      }
    }
  }
}

TEST(LocalizeScore, LowerHalfMeanOfKnownSets) {
  std::vector<float> odd = {5, 1, 4, 2, 3};  // ceil(5/2) = 3 smallest: 1, 2, 3
  EXPECT_FLOAT_EQ(ld::lower_half_mean(odd.data(), 5), 2.0f);
  std::vector<float> even = {4, 1, 3, 2};  // 2 smallest: 1, 2
  EXPECT_FLOAT_EQ(ld::lower_half_mean(even.data(), 4), 1.5f);
  std::vector<float> one = {0.7f};
  EXPECT_FLOAT_EQ(ld::lower_half_mean(one.data(), 1), 0.7f);
  EXPECT_EQ(ld::lower_half_mean(nullptr, 0), 0.0f);
  std::vector<float> ties = {0.5f, 0.5f, 0.9f, 0.9f, 0.5f, 0.9f};  // 3 smallest are the 0.5s
  EXPECT_FLOAT_EQ(ld::lower_half_mean(ties.data(), 6), 0.5f);
}

TEST(LocalizeScore, BoxIouAndIntersectOverMin) {
  Component a{0, 0, 4, 20, 80, 0}, b{0, 0, 4, 13, 52, 0};
  EXPECT_FLOAT_EQ(ld::box_iou(a, b), 0.65f);
  EXPECT_FLOAT_EQ(ld::box_intersect_over_min(a, b), 1.0f);
  Component c{10, 10, 12, 12, 4, 0};
  EXPECT_EQ(ld::box_iou(a, c), 0.0f);
}

TEST(LocalizeScore, RescoreFeaturesOfKnownBoxes) {
  // A 200 x 100 frame, boxes sorted by score: a (rank 0), b inside a, c apart.
  const Box boxes[3] = {{10, 10, 80, 40, 0.8f, BoxSource::kMask, 0.75f},
                        {20, 20, 20, 10, 0.5f, BoxSource::kRecon, 1.0f},
                        {150, 50, 10, 40, 0.25f, BoxSource::kMerged, 0.5f}};
  float f[kRescoreFeatures];
  ld::rescore_features(boxes, 3, 0, 200.0f, 100.0f, f);
  EXPECT_FLOAT_EQ(f[0], 0.8f);
  EXPECT_FLOAT_EQ(f[1], 0.8f * 0.8f);
  const double la = std::log(3200.0 / 20000.0 + 1e-6);
  EXPECT_FLOAT_EQ(f[2], static_cast<float>(la));
  EXPECT_FLOAT_EQ(f[3], static_cast<float>(la * la));
  EXPECT_FLOAT_EQ(f[4], static_cast<float>(std::log(2.0)));
  EXPECT_FLOAT_EQ(f[5], static_cast<float>(std::log(2.0)));
  EXPECT_FLOAT_EQ(f[6], 0.0f);
  EXPECT_FLOAT_EQ(f[7], 0.3f);
  EXPECT_FLOAT_EQ(f[8], 200.0f / 3200.0f);  // b lies inside a: IoU = 200 / 3200
  EXPECT_FLOAT_EQ(f[9], 1.0f);              // a contains b
  EXPECT_FLOAT_EQ(f[10], 0.0f);
  EXPECT_FLOAT_EQ(f[11], 0.3f);   // centre y 30 / 100
  EXPECT_FLOAT_EQ(f[12], 0.25f);  // centre x 50 / 200
  EXPECT_FLOAT_EQ(f[13], 0.0f);   // kMask
  EXPECT_FLOAT_EQ(f[14], 0.0f);
  EXPECT_FLOAT_EQ(f[15], 0.75f);  // fill
  Box ctx = boxes[0];
  ctx.anomaly_in = 0.5f, ctx.anomaly_ring = 0.25f, ctx.recon_in = 2.0f, ctx.recon_ring = 0.125f;
  ctx.table_ring = 0.75f;
  ld::rescore_features(&ctx, 1, 0, 200.0f, 100.0f, f);
  EXPECT_FLOAT_EQ(f[16], 0.5f);
  EXPECT_FLOAT_EQ(f[17], 0.25f);
  EXPECT_FLOAT_EQ(f[18], 2.0f);
  EXPECT_FLOAT_EQ(f[19], 0.125f);
  EXPECT_FLOAT_EQ(f[20], 0.75f);
  ld::rescore_features(boxes, 3, 1, 200.0f, 100.0f, f);
  EXPECT_FLOAT_EQ(f[6], 0.1f);
  EXPECT_FLOAT_EQ(f[9], 0.0f);
  EXPECT_FLOAT_EQ(f[10], 1.0f);  // b is held by a
  EXPECT_FLOAT_EQ(f[13], 1.0f);  // kRecon
  EXPECT_FLOAT_EQ(f[14], 0.0f);
  ld::rescore_features(boxes, 3, 2, 200.0f, 100.0f, f);
  EXPECT_FLOAT_EQ(f[4], static_cast<float>(std::log(0.25)));
  EXPECT_FLOAT_EQ(f[5], static_cast<float>(std::log(4.0)));
  EXPECT_FLOAT_EQ(f[8], 0.0f);
  EXPECT_FLOAT_EQ(f[13], 0.0f);
  EXPECT_FLOAT_EQ(f[14], 1.0f);  // kMerged
  EXPECT_FLOAT_EQ(f[15], 0.5f);
  // A box of zero width: the aspect uses max(w, 1), the area the 1e-6 guard.
  const Box thin[1] = {{5, 5, 0, 4, 0.1f, BoxSource::kMask}};
  ld::rescore_features(thin, 1, 0, 200.0f, 100.0f, f);
  EXPECT_FLOAT_EQ(f[2], static_cast<float>(std::log(1e-6)));
  EXPECT_FLOAT_EQ(f[4], static_cast<float>(std::log(0.25)));
  float w[kRescoreFeatures] = {};
  w[0] = 2.0f;
  EXPECT_FLOAT_EQ(ld::rescore_score(w, -0.2f, f), static_cast<float>(1.0 / (1.0 + std::exp(0.0))));
}

// --- whole pipeline on hand-made maps ----------------------------------------------------------

TEST(Localize, ComponentsFilteredByArea) {
  Maps m(32);
  m.anomaly(1, 1, 6, 4);     // 15 px
  m.anomaly(10, 1, 14, 5);   // 16 px
  m.anomaly(1, 20, 18, 21);  // 17 px
  LocalizeConfig cfg;
  cfg.min_area = 16;
  Localizer l = make(cfg, 32);
  Box boxes[16];
  const int n = l.run(m.out.data(), m.in.data(), 32, 32, boxes);
  ASSERT_EQ(l.mask_components().size(), 2u);
  EXPECT_EQ(l.mask_components()[0].area, 16);
  EXPECT_EQ(l.mask_components()[0].x0, 10);
  EXPECT_EQ(l.mask_components()[0].x1, 14);
  EXPECT_EQ(l.mask_components()[0].y1, 5);
  EXPECT_EQ(l.mask_components()[1].area, 17);
  EXPECT_EQ(n, 2);
  EXPECT_TRUE(l.recon_components().empty());
}

TEST(Localize, ConnectivityFourVersusEight) {
  Maps m(16);
  m.anomaly(2, 2, 4, 4);  // 2x2 block
  m.anomaly(4, 4, 6, 6);  // touching diagonally
  LocalizeConfig cfg = small_config();
  cfg.connectivity = 8;
  Localizer l8 = make(cfg, 16);
  Box boxes[16];
  l8.run(m.out.data(), m.in.data(), 16, 16, boxes);
  ASSERT_EQ(l8.mask_components().size(), 1u);
  EXPECT_EQ(l8.mask_components()[0].area, 8);
  cfg.connectivity = 4;
  Localizer l4 = make(cfg, 16);
  l4.run(m.out.data(), m.in.data(), 16, 16, boxes);
  EXPECT_EQ(l4.mask_components().size(), 2u);
}

TEST(Localize, LowerHalfScoresOfComponents) {
  Maps m(16);
  // Mask blob of 16 px: 8 at p = 0.5 (logit 0), 8 at sigmoid(2).
  m.anomaly(2, 2, 6, 4, 0.0f);
  m.anomaly(2, 4, 6, 6, 2.0f);
  // Recon blob of 16 px: 8 at S_r = 0.6, 8 saturated (2.0 / s_r > 1).
  m.recon(10, 10, 14, 12, 0.6f);
  m.recon(10, 12, 14, 14, 2.0f);
  LocalizeConfig cfg = small_config();
  cfg.anomaly_threshold = 0.3f;
  cfg.recon_threshold = 0.3f;
  Localizer l = make(cfg, 16);
  Box boxes[16];
  l.run(m.out.data(), m.in.data(), 16, 16, boxes);
  ASSERT_EQ(l.mask_components().size(), 1u);
  ASSERT_EQ(l.recon_components().size(), 1u);
  EXPECT_FLOAT_EQ(l.mask_components()[0].score, 0.5f);
  EXPECT_FLOAT_EQ(l.recon_components()[0].score, 0.6f);
  EXPECT_FLOAT_EQ(l.recon_score()[12 * 16 + 10], 1.0f);  // min(2 / 1, 1)
}

TEST(Localize, ReconChannelWeightsAndScale) {
  Maps m(16);
  m.fill(1, 2, 2, 8, 8, -0.3f);  // |G error| = 0.3
  m.fill(2, 2, 2, 8, 8, 0.5f);   // |B error| = 0.5
  LocalizeConfig cfg = small_config();
  cfg.recon_scale = 2.0f;
  cfg.recon_channel_weight[1] = 2.0f;
  Localizer l = make(cfg, 16);
  Box boxes[16];
  l.run(m.out.data(), m.in.data(), 16, 16, boxes);
  EXPECT_FLOAT_EQ(l.recon_score()[3 * 16 + 3], (2.0f * 0.3f + 0.5f) / 2.0f);
  EXPECT_EQ(l.recon_score()[0], 0.0f);
}

TEST(Localize, TableMaskGatesAnomaliesAndReconError) {
  Maps m(32);
  m.fill(3, 16, 0, 32, 32, -10.0f);  // no table for x >= 16
  m.anomaly(10, 10, 22, 14);
  m.recon(10, 20, 22, 24, 5.0f);
  Localizer l = make(small_config(), 32);
  Box boxes[16];
  l.run(m.out.data(), m.in.data(), 32, 32, boxes);
  // Column 15's disc has 29 of 49 taps on the table (0.59 > 0.5), column 16 only 20 (0.41).
  EXPECT_EQ(l.table_mask()[12 * 32 + 15], 1);
  EXPECT_EQ(l.table_mask()[12 * 32 + 16], 0);
  EXPECT_EQ(l.anomaly_prob()[12 * 32 + 18], 0.0f);
  EXPECT_EQ(l.anomaly_mask()[12 * 32 + 18], 0);
  EXPECT_EQ(l.recon_score()[22 * 32 + 18], 0.0f);
  ASSERT_EQ(l.mask_components().size(), 1u);
  EXPECT_EQ(l.mask_components()[0].x0, 10);
  EXPECT_EQ(l.mask_components()[0].x1, 16);
  ASSERT_EQ(l.recon_components().size(), 1u);
  EXPECT_EQ(l.recon_components()[0].x1, 16);
}

TEST(Localize, DedupeStrictlyAboveMergeIou) {
  // Mask box 4x13 inside recon box 4x20: IoU = 52 / 80 = 0.65 exactly (not > 0.65): both kept.
  Box boxes[16];
  {
    Maps m(32);
    m.recon(4, 4, 8, 24, 0.8f);
    m.anomaly(4, 4, 8, 17);
    Localizer l = make(small_config(), 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 2);
    EXPECT_EQ(boxes[0].source, BoxSource::kMask);
    EXPECT_EQ(boxes[1].source, BoxSource::kRecon);
    EXPECT_NEAR(boxes[0].score, kSig10 * 0.65f, 1e-6f);  // adjusted by best IoU 0.65 > floor
    EXPECT_NEAR(boxes[1].score, 0.8f * 0.65f, 1e-6f);
  }
  {
    // 4x14 inside 4x20: IoU 0.7 > 0.65: only the higher-scoring mask box survives, as kMerged.
    Maps m(32);
    m.recon(4, 4, 8, 24, 0.8f);
    m.anomaly(4, 4, 8, 18);
    Localizer l = make(small_config(), 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 1);
    EXPECT_EQ(boxes[0].source, BoxSource::kMerged);
    EXPECT_NEAR(boxes[0].score, kSig10 * 0.7f, 1e-6f);
    EXPECT_FLOAT_EQ(boxes[0].h, 14.0f);  // the mask box, not the union
  }
  {
    // Same, but the recon box scores higher: the recon box is the one kept.
    Maps m(32);
    m.recon(4, 4, 8, 24, 5.0f);    // S_r = 1
    m.anomaly(4, 4, 8, 18, 0.5f);  // p = 0.62
    Localizer l = make(small_config(), 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 1);
    EXPECT_EQ(boxes[0].source, BoxSource::kMerged);
    EXPECT_FLOAT_EQ(boxes[0].h, 20.0f);
    EXPECT_NEAR(boxes[0].score, 1.0f * 0.7f, 1e-6f);
  }
}

TEST(Localize, DropsBoxIntersectingSeveralOfTheOtherType) {
  Maps m(32);
  m.anomaly(2, 10, 30, 20);      // one fused mask blob
  m.recon(4, 12, 10, 18, 0.9f);  // two separated recon blobs inside it
  m.recon(20, 12, 26, 18, 0.9f);
  Box boxes[16];
  {
    Localizer l = make(small_config(), 32);  // multi_intersect_count = 2
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 2);
    EXPECT_EQ(boxes[0].source, BoxSource::kRecon);
    EXPECT_EQ(boxes[1].source, BoxSource::kRecon);
    EXPECT_FLOAT_EQ(boxes[0].x, 4.0f);  // equal scores: raster order
    EXPECT_FLOAT_EQ(boxes[1].x, 20.0f);
  }
  {
    LocalizeConfig cfg = small_config();
    cfg.multi_intersect_count = 3;
    Localizer l = make(cfg, 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 3);
    EXPECT_EQ(boxes[0].source, BoxSource::kMask);
  }
  {
    LocalizeConfig cfg = small_config();
    cfg.multi_intersect_frac = 1.0f;  // intersection / min area is 1, not > 1
    Localizer l = make(cfg, 32);
    EXPECT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 3);
  }
}

TEST(Localize, ScoreFloorForSingleSourceAnomalies) {
  Maps m(32);
  m.anomaly(2, 2, 8, 8);
  Box boxes[16];
  for (float floor : {0.0f, 0.3f, 1.0f}) {
    LocalizeConfig cfg = small_config();
    cfg.score_floor = floor;
    Localizer l = make(cfg, 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 1);
    EXPECT_NEAR(boxes[0].score, kSig10 * floor, 1e-6f) << floor;
  }
  LocalizeConfig cfg = small_config();
  cfg.score_floor = 0.3f;
  cfg.min_score = 0.31f;  // 0.3 * sigmoid(10) < 0.31: dropped
  Localizer l = make(cfg, 32);
  EXPECT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 0);
}

TEST(Localize, ScoreAdjustmentByMaskIou) {
  // Mask: a full 10x10 block; recon: its 1-px frame (36 px), same box (box IoU 1, mask IoU 0.36).
  Maps m(32);
  m.anomaly(2, 2, 12, 12);
  m.recon(2, 2, 12, 12, 0.9f);
  m.recon(3, 3, 11, 11, 0.0f);
  LocalizeConfig cfg = small_config();
  cfg.merge_iou = 1.0f;  // IoU never exceeds 1: no dedupe
  Box boxes[16];
  {
    Localizer l = make(cfg, 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 2);
    EXPECT_NEAR(boxes[0].score, kSig10 * 1.0f, 1e-6f);
    EXPECT_NEAR(boxes[1].score, 0.9f * 1.0f, 1e-6f);
  }
  {
    cfg.use_mask_iou = true;
    Localizer l = make(cfg, 32);
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 2);
    EXPECT_NEAR(boxes[0].score, kSig10 * 0.5f, 1e-6f);  // 0.36 < floor 0.5
    cfg.score_floor = 0.1f;
    Localizer l2 = make(cfg, 32);
    ASSERT_EQ(l2.run(m.out.data(), m.in.data(), 32, 32, boxes), 2);
    EXPECT_NEAR(boxes[0].score, kSig10 * 0.36f, 1e-6f);
    EXPECT_NEAR(boxes[1].score, 0.9f * 0.36f, 1e-6f);
  }
}

TEST(Localize, MapsBoxesToNonSquareFrames) {
  Maps m(32);
  m.anomaly(4, 8, 12, 16);
  m.anomaly(24, 26, 32, 32, 2.0f);  // touches the right and bottom edges, lower score
  Localizer l = make(small_config(), 32);
  Box boxes[16];
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 1920, 1440, boxes), 2);
  // x scale 1920 / 32 = 60, y scale 1440 / 32 = 45 (squash resize).
  EXPECT_FLOAT_EQ(boxes[0].x, 240.0f);
  EXPECT_FLOAT_EQ(boxes[0].w, 480.0f);
  EXPECT_FLOAT_EQ(boxes[0].y, 360.0f);
  EXPECT_FLOAT_EQ(boxes[0].h, 360.0f);
  EXPECT_FLOAT_EQ(boxes[1].x + boxes[1].w, 1920.0f);
  EXPECT_FLOAT_EQ(boxes[1].y + boxes[1].h, 1440.0f);
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 640, 480, boxes), 2);
  EXPECT_FLOAT_EQ(boxes[0].x, 80.0f);
  EXPECT_FLOAT_EQ(boxes[0].w, 160.0f);
  EXPECT_FLOAT_EQ(boxes[0].y, 120.0f);
  EXPECT_FLOAT_EQ(boxes[0].h, 120.0f);
  EXPECT_FLOAT_EQ(boxes[1].x, 480.0f);
  EXPECT_FLOAT_EQ(boxes[1].h, 90.0f);
  EXPECT_EQ(l.run(m.out.data(), m.in.data(), 0, 480, boxes), -1);
}

TEST(Localize, SortsByScoreAndCapsDetections) {
  Maps m(32);
  m.anomaly(1, 1, 5, 5, 1.0f);
  m.anomaly(10, 1, 14, 5, 3.0f);
  m.anomaly(20, 1, 24, 5, 2.0f);
  Localizer l = make(small_config(), 32, 2);
  Box boxes[2];
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 2);
  EXPECT_FLOAT_EQ(boxes[0].x, 10.0f);
  EXPECT_FLOAT_EQ(boxes[1].x, 20.0f);
  EXPECT_GT(boxes[0].score, boxes[1].score);
}

TEST(Localize, ComponentCapIsCounted) {
  Maps m(32);
  for (int i = 0; i < 5; ++i) m.anomaly(1 + 6 * i, 1, 4 + 6 * i, 4);  // 5 blobs of 9 px
  LocalizeConfig cfg = small_config();
  cfg.max_components = 3;
  Localizer l = make(cfg, 32);
  Box boxes[16];
  EXPECT_EQ(l.run(m.out.data(), m.in.data(), 32, 32, boxes), 3);
  EXPECT_EQ(l.dropped_components(), 2);
}

// --- step 5b: splitting components at their necks ---------------------------------------------

// Two discs on the row y = 32 of a 64 x 64 map, centres x0 and x1, joined by a 3-px bridge
// (rows 31..33) over [bridge_x0, bridge_x1).
Maps bridged_discs(int x0, int r0, int x1, int r1, int bridge_x0, int bridge_x1) {
  Maps m(64);
  m.disc(x0, 32, r0);
  m.disc(x1, 32, r1);
  m.anomaly(bridge_x0, 31, bridge_x1, 34);
  return m;
}
// Two discs of radius 10, centres 28 px apart.
Maps two_discs() { return bridged_discs(16, 10, 44, 10, 24, 37); }
// A disc of radius 12 and one of radius 5.
Maps big_and_small_disc() { return bridged_discs(18, 12, 46, 5, 28, 43); }

// Two discs of radius 10 joined by a 3-px bridge: one component until split_depth cuts the
// bridge; then each disc comes back as its own box, the bridge shared at its midpoint.
TEST(LocalizeSplit, TouchingDiscsComeApartAtTheNeck) {
  Maps m = two_discs();
  LocalizeConfig cfg = small_config();
  Box boxes[16];
  Localizer whole = make(cfg, 64);
  ASSERT_EQ(whole.run(m.out.data(), m.in.data(), 64, 64, boxes), 1);
  EXPECT_FLOAT_EQ(boxes[0].x, 6.0f);
  EXPECT_FLOAT_EQ(boxes[0].w, 49.0f);
  cfg.split_depth = 4;
  Localizer split = make(cfg, 64);
  ASSERT_EQ(split.run(m.out.data(), m.in.data(), 64, 64, boxes), 2);
  ASSERT_EQ(split.mask_components().size(), 2u);
  const Component& a = split.mask_components()[0];  // raster order of the first pixel: left disc
  const Component& b = split.mask_components()[1];
  EXPECT_EQ(a.x0, 6);
  EXPECT_EQ(b.x1, 55);
  EXPECT_EQ(a.y0, 22);
  EXPECT_EQ(a.y1, 43);
  EXPECT_EQ(b.y0, 22);
  EXPECT_EQ(b.y1, 43);
  EXPECT_EQ(a.x1, b.x0);  // the parts tile the component
  EXPECT_GE(a.x1, 29);
  EXPECT_LE(a.x1, 31);
  EXPECT_EQ(a.area + b.area, whole.mask_components()[0].area);
}

// A convex blob has one core at any depth; deeper than its half-width it has none. Either way it
// stays one box.
TEST(LocalizeSplit, ConvexBlobStaysWhole) {
  Maps m(64);
  m.anomaly(10, 20, 40, 40);  // 30 x 20
  for (int depth : {2, 4, 9, 12}) {
    LocalizeConfig cfg = small_config();
    cfg.split_depth = depth;
    Localizer l = make(cfg, 64);
    Box boxes[16];
    ASSERT_EQ(l.run(m.out.data(), m.in.data(), 64, 64, boxes), 1) << depth;
    EXPECT_FLOAT_EQ(boxes[0].x, 10.0f);
    EXPECT_FLOAT_EQ(boxes[0].y, 20.0f);
    EXPECT_FLOAT_EQ(boxes[0].w, 30.0f);
    EXPECT_FLOAT_EQ(boxes[0].h, 20.0f);
  }
}

// A big disc (r 12) and a small one (r 5, deepest pixel 16 chamfer units = 5.3 px) on a bridge:
// at split_depth 4 both have cores; split_rise 2 (cut + 2 px = 18 units) leaves the small one
// without a seed, so nothing is split; split_rise 1 (15 units) keeps both.
TEST(LocalizeSplit, RiseIgnoresShallowCores) {
  Maps m = big_and_small_disc();
  LocalizeConfig cfg = small_config();
  cfg.split_depth = 4;
  Box boxes[16];
  for (auto [rise, want] : {std::pair{0, 2}, std::pair{1, 2}, std::pair{2, 1}, std::pair{8, 1}}) {
    cfg.split_rise = rise;
    Localizer l = make(cfg, 64);
    EXPECT_EQ(l.run(m.out.data(), m.in.data(), 64, 64, boxes), want) << "split_rise " << rise;
  }
}

// Parts are components of their own: under min_area they are dropped like any other, and the
// kept part's box no longer reaches over the dropped one.
TEST(LocalizeSplit, PartsUnderMinAreaAreDropped) {
  Maps m = big_and_small_disc();
  LocalizeConfig cfg = small_config();
  cfg.min_area = 200;  // the big disc has 441 px, the small part about 100
  Box boxes[16];
  Localizer whole = make(cfg, 64);
  ASSERT_EQ(whole.run(m.out.data(), m.in.data(), 64, 64, boxes), 1);
  EXPECT_FLOAT_EQ(boxes[0].x + boxes[0].w, 52.0f);
  cfg.split_depth = 4;
  Localizer split = make(cfg, 64);
  ASSERT_EQ(split.run(m.out.data(), m.in.data(), 64, 64, boxes), 1);
  EXPECT_FLOAT_EQ(boxes[0].x, 6.0f);
  EXPECT_LT(boxes[0].x + boxes[0].w, 40.0f);
}

// Splitting the reconstruction mask works the same way, and the split parts take part in the
// cross-type dedupe like unsplit components (here each recon part merges with its mask box).
TEST(LocalizeSplit, ReconComponentsSplitAndMerge) {
  Maps m = two_discs();
  for (int y = 0; y < 64; ++y)
    for (int x = 0; x < 64; ++x)
      if (m.at(4, x, y) > 0) m.at(0, x, y) = 2.0f;  // the same shape as reconstruction error
  LocalizeConfig cfg = small_config();
  cfg.split_depth = 4;
  Localizer l = make(cfg, 64);
  Box boxes[16];
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 64, 64, boxes), 2);
  EXPECT_EQ(l.recon_components().size(), 2u);
  EXPECT_EQ(boxes[0].source, BoxSource::kMerged);
  EXPECT_EQ(boxes[1].source, BoxSource::kMerged);
}

// score_mix blends the other map's mean into a component's score: a mask blob with
// reconstruction error under half of it gets (1 - m) * P_a + m * mean(S_r).
TEST(Localize, ScoreMixBlendsTheOtherMapsMean) {
  Maps m(32);
  m.anomaly(4, 4, 12, 12);      // 64 px of P_a = sigmoid(10)
  m.recon(4, 4, 12, 8, 10.0f);  // S_r = 1 on the top half (32 px), 0 below
  LocalizeConfig cfg = small_config();
  cfg.recon_threshold = 0.99f;  // keep the recon component out of the way: S_r = 1 > 0.99 ...
  cfg.min_area = 40;            // ... but 32 px < min_area
  cfg.score_floor = 1.0f;       // no cross-type adjustment
  Box boxes[16];
  Localizer plain = make(cfg, 32);
  ASSERT_EQ(plain.run(m.out.data(), m.in.data(), 32, 32, boxes), 1);
  EXPECT_FLOAT_EQ(boxes[0].score, kSig10);
  cfg.score_mix = 0.25f;
  Localizer mixed = make(cfg, 32);
  ASSERT_EQ(mixed.run(m.out.data(), m.in.data(), 32, 32, boxes), 1);
  EXPECT_FLOAT_EQ(boxes[0].score, 0.75f * kSig10 + 0.25f * 0.5f);
  cfg.score_mix = 1.5f;
  EXPECT_FALSE(Localizer::configure(cfg, 32, 16));
}

TEST(Localize, RescoreReordersBeforeTheCap) {
  Maps m(64);
  m.anomaly(2, 2, 6, 6, 3.0f);     // small, most confident
  m.anomaly(20, 2, 36, 18, 1.0f);  // large, least confident
  m.anomaly(40, 40, 48, 48, 2.0f);
  LocalizeConfig cfg = small_config();
  cfg.anomaly_threshold = 0.6f;
  Box all[16];
  Localizer plain = make(cfg, 64);
  const int n = plain.run(m.out.data(), m.in.data(), 64, 64, all);
  ASSERT_EQ(n, 3);
  EXPECT_FLOAT_EQ(all[0].x, 2.0f);  // by the step-9 score: small, then (40, 40), then large
  EXPECT_FLOAT_EQ(all[2].x, 20.0f);
  // A learned score that prefers large boxes: the order flips, and the cap of 2 keeps the two
  // largest (the cut comes after the rescore).
  cfg.rescore = true;
  cfg.rescore_weight[2] = 1.0f;  // log_area
  cfg.rescore_bias = 0.5f;
  Localizer rescored = make(cfg, 64, 2);
  Box top[2];
  ASSERT_EQ(rescored.run(m.out.data(), m.in.data(), 64, 64, top), 2);
  EXPECT_FLOAT_EQ(top[0].x, 20.0f);
  EXPECT_FLOAT_EQ(top[1].x, 40.0f);
  // Each score is the model's sigmoid over the features of the un-rescored list.
  float f[kRescoreFeatures];
  ld::rescore_features(all, n, 2, 64.0f, 64.0f, f);
  EXPECT_FLOAT_EQ(top[0].score, ld::rescore_score(cfg.rescore_weight, 0.5f, f));
  const double z = 0.5 + std::log(256.0 / 4096.0 + 1e-6);  // 16 x 16 of a 64 x 64 frame
  EXPECT_FLOAT_EQ(top[0].score, static_cast<float>(1.0 / (1.0 + std::exp(-z))));
  EXPECT_EQ(top[0].source, all[2].source);
  // min_score cuts on the final score: all step-9 scores are above 0.3, but only the large box's
  // learned score (about 0.09) is above 0.05.
  ASSERT_GT(all[2].score, 0.3f);
  cfg.min_score = 0.05f;
  Localizer cut = make(cfg, 64);
  Box kept[16];
  ASSERT_EQ(cut.run(m.out.data(), m.in.data(), 64, 64, kept), 1);
  EXPECT_FLOAT_EQ(kept[0].x, 20.0f);
  EXPECT_FLOAT_EQ(kept[0].score, top[0].score);
}

TEST(LocalizeScore, PoolNmsSortsStablyDedupesAndCuts) {
  // b overlaps a with IoU 0.6 (10 x 10 boxes 2.5 px apart: 75 / 125); c ties a's score.
  Box in[5] = {box(0, 0, 10, 10, 0.5f), box(2.5f, 0, 10, 10, 0.9f), box(50, 50, 4, 4, 0.5f),
               box(80, 0, 10, 10, 0.2f), box(0, 80, 10, 10, 0.01f)};
  Box b[5];
  std::copy_n(in, 5, b);
  // At 0.5 the lower-scored a goes (IoU 0.6 > 0.5); ties keep their input order (a before c).
  ASSERT_EQ(ld::pool_nms(b, 5, 0.5f, 10, 0.0f), 4);
  EXPECT_FLOAT_EQ(b[0].score, 0.9f);
  EXPECT_FLOAT_EQ(b[1].x, 50.0f);
  EXPECT_FLOAT_EQ(b[2].x, 80.0f);
  EXPECT_FLOAT_EQ(b[3].x, 0.0f);
  EXPECT_FLOAT_EQ(b[3].y, 80.0f);
  // At 0.65 both overlapping boxes stay, a before c (stable); the cap and min_score cut.
  std::copy_n(in, 5, b);
  ASSERT_EQ(ld::pool_nms(b, 5, 0.65f, 10, 0.0f), 5);
  EXPECT_FLOAT_EQ(b[1].x, 0.0f);
  EXPECT_FLOAT_EQ(b[1].y, 0.0f);
  EXPECT_FLOAT_EQ(b[2].x, 50.0f);
  std::copy_n(in, 5, b);
  EXPECT_EQ(ld::pool_nms(b, 5, 0.65f, 2, 0.0f), 2);
  std::copy_n(in, 5, b);
  EXPECT_EQ(ld::pool_nms(b, 5, 0.65f, 10, 0.1f), 4);  // the 0.01 box is cut
  // An identical duplicate is always dropped, even at IoU 0.99.
  Box dup[2] = {box(5, 5, 20, 20, 0.3f), box(5, 5, 20, 20, 0.3f)};
  EXPECT_EQ(ld::pool_nms(dup, 2, 0.99f, 10, 0.0f), 1);
  EXPECT_EQ(ld::pool_nms(dup, 0, 0.5f, 10, 0.0f), 0);
}

TEST(LocalizeScore, PoolSoftNmsDecaysOverlapsInsteadOfDroppingThem) {
  // b overlaps a with IoU 0.8 (10 x 8 inside 10 x 10); d, a 10 x 10 box dy px below a, with IoU
  // 0.3 (intersection I = 10 (10 - dy) = 0.3 (200 - I), I = 60 / 1.3) and b with IoU 0.17; c is
  // apart.
  const float dy = 10.0f * (1.0f - 0.6f / 1.3f);
  Box in[4] = {box(0, 0, 10, 10, 0.9f), box(0, 0, 10, 8, 0.8f), box(50, 50, 10, 10, 0.5f),
               box(0, dy, 10, 10, 0.7f)};
  Box b[4];
  // Greedy NMS at 0.5 drops b; d (IoU 0.3) stays.
  std::copy_n(in, 4, b);
  ASSERT_EQ(ld::pool_nms(b, 4, 0.5f, 10, 0.0f), 3);
  EXPECT_FLOAT_EQ(b[0].score, 0.9f);
  EXPECT_FLOAT_EQ(b[1].score, 0.7f);
  EXPECT_FLOAT_EQ(b[2].score, 0.5f);
  // Soft, p = 1: b stays at 0.8 (1 - 0.8) = 0.16 and comes last; d is under the threshold.
  std::copy_n(in, 4, b);
  ASSERT_EQ(ld::pool_nms(b, 4, 0.5f, 10, 0.0f, 1.0f), 4);
  EXPECT_FLOAT_EQ(b[0].score, 0.9f);
  EXPECT_FLOAT_EQ(b[1].score, 0.7f);
  EXPECT_FLOAT_EQ(b[2].score, 0.5f);
  EXPECT_FLOAT_EQ(b[3].h, 8.0f);
  EXPECT_NEAR(b[3].score, 0.16, 1e-6);
  // p = 2: 0.8 * 0.04; at threshold 0.2 d decays too, by (1 - 0.3)^2, below c.
  std::copy_n(in, 4, b);
  ASSERT_EQ(ld::pool_nms(b, 4, 0.2f, 10, 0.0f, 2.0f), 4);
  EXPECT_FLOAT_EQ(b[1].score, 0.5f);
  EXPECT_NEAR(b[2].score, 0.7 * 0.49, 1e-5);
  EXPECT_NEAR(b[3].score, 0.8 * 0.04, 1e-6);
  // (d, kept third, does not decay b further: IoU 0.17 < 0.2.) min_score stops at the first
  // remaining box under it; max_keep caps.
  std::copy_n(in, 4, b);
  EXPECT_EQ(ld::pool_nms(b, 4, 0.5f, 10, 0.2f, 1.0f), 3);
  std::copy_n(in, 4, b);
  EXPECT_EQ(ld::pool_nms(b, 4, 0.5f, 2, 0.0f, 1.0f), 2);
  // Equal scores: the first in input order is kept first; an exact duplicate decays to 0.
  Box dup[3] = {box(5, 5, 20, 20, 0.3f), box(40, 5, 20, 20, 0.3f), box(5, 5, 20, 20, 0.3f)};
  ASSERT_EQ(ld::pool_nms(dup, 3, 0.5f, 10, 0.0f, 1.0f), 3);
  EXPECT_FLOAT_EQ(dup[0].x, 5.0f);
  EXPECT_FLOAT_EQ(dup[1].x, 40.0f);
  EXPECT_FLOAT_EQ(dup[2].score, 0.0f);
  EXPECT_EQ(ld::pool_nms(dup, 0, 0.5f, 10, 0.0f, 1.0f), 0);
}

TEST(LocalizeScore, PoolSupportRaisesBoxesOtherMembersAgreeOn) {
  auto row_box = [](float x, float w, float score) { return box(x, 0, w, 10, score); };
  // Three members. The first box (member 0) is found by member 1 (IoU 1) and twice by member 2
  // (IoU 0.9 and 0.95, counted once); the box at x 50 (member 0) by nobody: the one at x 55
  // (member 1) overlaps it at IoU 1 / 3.
  Box boxes[6] = {row_box(0, 10, 0.5f),      row_box(0, 10, 0.4f),  row_box(1, 9, 0.3f),
                  row_box(0.5f, 9.5f, 0.2f), row_box(50, 10, 0.6f), row_box(55, 10, 0.1f)};
  const std::uint8_t member[6] = {0, 1, 2, 2, 0, 1};
  auto expect = [](double s, int k) {
    return static_cast<float>(1.0 / (1.0 + std::exp(-(std::log(s / (1 - s)) + 2.0 * k / 2.0))));
  };
  ld::pool_support(boxes, member, 6, 3, 0.7f, 2.0f);
  EXPECT_FLOAT_EQ(boxes[0].score, expect(0.5, 2));
  EXPECT_FLOAT_EQ(boxes[1].score, expect(0.4, 2));  // members 0 and 2
  EXPECT_FLOAT_EQ(boxes[2].score, expect(0.3, 2));  // its twin in member 2 does not count
  EXPECT_FLOAT_EQ(boxes[4].score, 0.6f);            // k = 0: unchanged
  EXPECT_FLOAT_EQ(boxes[5].score, 0.1f);
  // One member: nothing to agree with.
  Box one[1] = {row_box(0, 10, 0.5f)};
  const std::uint8_t m0[1] = {0};
  ld::pool_support(one, m0, 1, 1, 0.7f, 2.0f);
  EXPECT_FLOAT_EQ(one[0].score, 0.5f);
}

TEST(Localize, VariantsPoolTheirBoxesWithTheConfigurations) {
  Maps m(64);
  m.anomaly(2, 2, 10, 10, 3.0f);     // P 0.95: found at threshold 0.9 and 0.6
  m.anomaly(30, 30, 42, 40, 1.0f);   // P 0.73: only at threshold 0.6
  m.anomaly(50, 2, 60, 12, 0.405f);  // P 0.6: at neither (0.6 is not > 0.6)
  LocalizeConfig strict = small_config();
  strict.anomaly_threshold = 0.9f;
  LocalizeConfig loose = small_config();
  loose.anomaly_threshold = 0.6f;
  Box a[16], b[16], pooled[16];
  Localizer ls = make(strict, 64), ll = make(loose, 64);
  ASSERT_EQ(ls.run(m.out.data(), m.in.data(), 128, 128, a), 1);
  ASSERT_EQ(ll.run(m.out.data(), m.in.data(), 128, 128, b), 2);
  LocalizeConfig both = strict;
  both.variants.push_back(loose);
  Localizer lp = make(both, 64);
  // The shared box comes once (the configuration's own, ahead of its equal-scored duplicate),
  // then the variant's other box.
  ASSERT_EQ(lp.run(m.out.data(), m.in.data(), 128, 128, pooled), 2);
  EXPECT_FLOAT_EQ(pooled[0].x, a[0].x);
  EXPECT_FLOAT_EQ(pooled[0].score, a[0].score);
  EXPECT_FLOAT_EQ(pooled[1].x, 60.0f);
  EXPECT_FLOAT_EQ(pooled[1].w, 24.0f);
  EXPECT_FLOAT_EQ(pooled[1].score, b[1].score);
  // The cap applies to the pool; min_score (the configuration's) too.
  Localizer capped = make(both, 64, 1);
  Box one[1];
  ASSERT_EQ(capped.run(m.out.data(), m.in.data(), 128, 128, one), 1);
  EXPECT_FLOAT_EQ(one[0].x, a[0].x);
  both.min_score = (a[0].score + b[1].score) / 2;
  Localizer cut = make(both, 64);
  EXPECT_EQ(cut.run(m.out.data(), m.in.data(), 128, 128, pooled), 1);
  // variant_iou 1 keeps even the exact duplicate (IoU 1 is not > 1).
  both.min_score = 0.0f;
  both.variant_iou = 1.0f;
  Localizer all = make(both, 64);
  EXPECT_EQ(all.run(m.out.data(), m.in.data(), 128, 128, pooled), 3);
  // Dropped components of the variants are counted too.
  LocalizeConfig tiny = small_config();
  tiny.max_components = 1;
  tiny.anomaly_threshold = 0.6f;
  LocalizeConfig with_tiny = strict;
  with_tiny.variants.push_back(tiny);
  Localizer lt = make(with_tiny, 64);
  lt.run(m.out.data(), m.in.data(), 128, 128, pooled);
  EXPECT_EQ(lt.dropped_components(), 1);
  // The agreement term: the shared box (found by both members) rises, the other does not.
  both.variant_iou = 0.65f;
  both.variant_support = 2.0f;
  Localizer agree = make(both, 64);
  ASSERT_EQ(agree.run(m.out.data(), m.in.data(), 128, 128, pooled), 2);
  const double s0 = a[0].score;
  EXPECT_FLOAT_EQ(pooled[0].score,
                  static_cast<float>(1.0 / (1.0 + std::exp(-(std::log(s0 / (1 - s0)) + 2.0)))));
  EXPECT_FLOAT_EQ(pooled[1].score, b[1].score);
}

// Four pooled boxes of three members in a 200 x 100 frame: A (member 0) holds two disjoint parts
// B and C (member 1); D (member 2) nearly repeats A and holds B and most of C.
TEST(LocalizeScore, PoolFeaturesOfKnownBoxes) {
  const Box boxes[4] = {box(0, 0, 100, 100, 0.8f), box(0, 0, 40, 40, 0.6f),
                        box(60, 60, 40, 40, 0.5f), box(0, 0, 100, 90, 0.4f)};
  const std::uint8_t member[4] = {0, 1, 1, 2};
  std::vector<float> own(4 * kRescoreFeatures);
  for (std::size_t i = 0; i < own.size(); ++i) own[i] = static_cast<float>(i) + 0.5f;
  const int nf = pool_feature_count(3);
  ASSERT_EQ(nf, kPoolOwnFeatures + kRescoreFeatures + 3);
  std::vector<float> f(4 * nf, -7.0f);
  ld::pool_features(boxes, member, own.data(), 4, 3, 200.0f, 100.0f, f.data());
  auto at = [&](int i, int k) { return f[static_cast<std::size_t>(i) * nf + k]; };
  // A: D (IoU 0.9) supports it at 0.7 and 0.5 (1 of the 2 other members); parts B and C
  // (D is not under half its area); no container; D is the best other-member overlap; B and C
  // are disjoint parts, so split_pair = min(0.6, 0.5).
  EXPECT_FLOAT_EQ(at(0, 0), std::log(4.0f));
  EXPECT_FLOAT_EQ(at(0, 1), 0.5f);
  EXPECT_FLOAT_EQ(at(0, 2), 0.5f);
  EXPECT_FLOAT_EQ(at(0, 3), 1.1f / 3);
  EXPECT_FLOAT_EQ(at(0, 4), 0.6f);
  EXPECT_FLOAT_EQ(at(0, 5), 0.0f);
  EXPECT_FLOAT_EQ(at(0, 6), 0.0f);
  EXPECT_FLOAT_EQ(at(0, 7), 0.4f);
  EXPECT_FLOAT_EQ(at(0, 8), 0.5f);
  EXPECT_FLOAT_EQ(at(0, 9), static_cast<float>(std::log(0.5 + 1e-6)));
  EXPECT_FLOAT_EQ(at(0, 10), 0.0f);
  // B: inside A and D (containers 0.8 and 0.4), no overlap of IoU > 0.5, no parts; both its
  // containers split into two disjoint parts (D holds 1200 of C's 1600 pixels > 70 %).
  EXPECT_FLOAT_EQ(at(1, 0), static_cast<float>(std::log(0.6 / 0.4)));
  EXPECT_FLOAT_EQ(at(1, 1), 0.0f);
  EXPECT_FLOAT_EQ(at(1, 2), 0.0f);
  EXPECT_FLOAT_EQ(at(1, 3), 0.0f);
  EXPECT_FLOAT_EQ(at(1, 5), 1.2f / 3);
  EXPECT_FLOAT_EQ(at(1, 6), 0.8f);
  EXPECT_FLOAT_EQ(at(1, 7), 0.0f);
  EXPECT_FLOAT_EQ(at(1, 8), 0.0f);
  EXPECT_FLOAT_EQ(at(1, 10), 0.5f);
  EXPECT_FLOAT_EQ(at(3, 8), 0.5f);  // D's own split pair
  EXPECT_FLOAT_EQ(at(3, 1), 0.5f);  // A supports D
  // Every box: its own features after the pool's, then its member's indicator.
  for (int i = 0; i < 4; ++i) {
    for (int k = 0; k < kRescoreFeatures; ++k)
      EXPECT_EQ(at(i, kPoolOwnFeatures + k),
                own[static_cast<std::size_t>(i) * kRescoreFeatures + k]);
    for (int m = 0; m < 3; ++m)
      EXPECT_EQ(at(i, kPoolBaseFeatures + m), m == member[i] ? 1.0f : 0.0f);
  }
  // A single member: the support features are 0 (no other member), not a division by zero.
  const std::uint8_t alone[4] = {0, 0, 0, 0};
  std::vector<float> g(4 * pool_feature_count(1));
  ld::pool_features(boxes, alone, own.data(), 4, 1, 200.0f, 100.0f, g.data());
  EXPECT_EQ(g[1], 0.0f);
  EXPECT_EQ(g[7], 0.0f);
  EXPECT_FLOAT_EQ(g[3], 1.1f);  // the parts' scores over 1 member
}

// Two trees and a base margin: the walk goes left on x < threshold, right (left + 1) otherwise.
PoolModel two_tree_model(int features, int split_feature) {
  PoolModel m;
  m.features = features;
  m.base_margin = 0.1f;
  m.tree_start = {0, 3};
  PoolTreeNode split;
  split.feature = split_feature, split.value = 0.5f, split.left = 1;
  PoolTreeNode left, right, only;
  left.value = 1.0f, right.value = -1.0f, only.value = 0.25f;
  m.nodes = {split, left, right, only};
  return m;
}

TEST(LocalizeScore, PoolModelScoreWalksTheTrees) {
  const PoolModel m = two_tree_model(3, 2);
  const float low[3] = {9, 9, 0.3f}, at[3] = {9, 9, 0.5f};
  EXPECT_FLOAT_EQ(ld::pool_model_score(m, low), 1.0f / (1.0f + std::exp(-(0.1f + 1.0f + 0.25f))));
  EXPECT_FLOAT_EQ(ld::pool_model_score(m, at), 1.0f / (1.0f + std::exp(-(0.1f - 1.0f + 0.25f))));
}

// Two blobs on a 64 map: one that both pool members find, one only the loose variant finds; the
// configuration (strict) and its variant (loose) with a constant learned score (0.5) and a pool
// model of one tree on the "member 1" indicator.
struct TwoMemberPool {
  Maps m{64};
  LocalizeConfig both;
};
TwoMemberPool two_member_pool() {
  TwoMemberPool p;
  p.m.anomaly(2, 2, 10, 10, 3.0f);    // found by both members
  p.m.anomaly(30, 30, 42, 40, 1.0f);  // only by the loose variant
  LocalizeConfig strict = small_config();
  strict.anomaly_threshold = 0.9f;
  strict.rescore = true;  // a constant learned score: 0.5
  LocalizeConfig loose = strict;
  loose.anomaly_threshold = 0.6f;
  p.both = strict;
  p.both.variants.push_back(loose);
  p.both.pool_model = two_tree_model(pool_feature_count(2), kPoolBaseFeatures + 1);
  return p;
}
// two_tree_model()'s score on either side of its split.
const float kTreeHi = 1.0f / (1.0f + std::exp(-(0.1f + 1.0f + 0.25f)));
const float kTreeLo = 1.0f / (1.0f + std::exp(-(0.1f - 1.0f + 0.25f)));

// The pool model replaces the pooled boxes' scores. One tree on the "member 1" indicator
// (x < 0.5 -> leaf +1, else -1): the configuration's boxes rise, the variant's fall, so the
// configuration's copy of the shared box is kept and the variant's own box follows, low. On the
// "member 0" indicator the roles swap.
TEST(Localize, PoolModelScoresThePooledBoxes) {
  auto [m, both] = two_member_pool();
  const float hi = kTreeHi, lo = kTreeLo;
  Localizer l = make(both, 64);
  Box out[16];
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 128, 128, out), 2);
  EXPECT_FLOAT_EQ(out[0].score, hi);  // the configuration's shared box
  EXPECT_FLOAT_EQ(out[0].x, 4.0f);
  EXPECT_FLOAT_EQ(out[1].score, lo);  // the variant's own box (its shared copy is suppressed)
  EXPECT_FLOAT_EQ(out[1].x, 60.0f);
  both.pool_model = two_tree_model(pool_feature_count(2), kPoolBaseFeatures + 0);
  Localizer l0 = make(both, 64);
  ASSERT_EQ(l0.run(m.out.data(), m.in.data(), 128, 128, out), 2);
  EXPECT_FLOAT_EQ(out[0].score, hi);  // now both of the variant's boxes, in its order
  EXPECT_FLOAT_EQ(out[0].x, 4.0f);
  EXPECT_FLOAT_EQ(out[1].score, hi);
  EXPECT_FLOAT_EQ(out[1].x, 60.0f);
  // variant_iou 1 keeps the suppressed copy too, last, with its low score.
  both.variant_iou = 1.0f;
  Localizer all = make(both, 64);
  ASSERT_EQ(all.run(m.out.data(), m.in.data(), 128, 128, out), 3);
  EXPECT_FLOAT_EQ(out[2].score, lo);
  EXPECT_FLOAT_EQ(out[2].x, 4.0f);
}

TEST(Localize, PoolModelErrorsNameTheField) {
  LocalizeConfig base = small_config();
  base.rescore = true;
  base.variants.push_back(base);
  auto err = [](const LocalizeConfig& c) {
    auto l = Localizer::configure(c, 32, 8);
    return l ? std::string() : l.error().message;
  };
  LocalizeConfig c = base;
  c.pool_model = two_tree_model(pool_feature_count(2) - 1, 0);
  EXPECT_NE(err(c).find("LocalizeConfig.pool_model.features: expected " +
                        std::to_string(pool_feature_count(2))),
            std::string::npos)
      << err(c);
  c.pool_model = two_tree_model(pool_feature_count(2), pool_feature_count(2));
  EXPECT_NE(err(c).find("pool_model.trees[0].node[0].feature"), std::string::npos) << err(c);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);
  c.pool_model.nodes[0].left = 2;  // the right child would lie outside the tree
  EXPECT_NE(err(c).find("pool_model.trees[0].node[0].left"), std::string::npos) << err(c);
  c.pool_model.nodes[0].left = 0;  // a loop
  EXPECT_NE(err(c).find("pool_model.trees[0].node[0].left"), std::string::npos) << err(c);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);
  c.pool_model.nodes[3].value = NAN;
  EXPECT_NE(err(c).find("pool_model.trees[1].node[0].value"), std::string::npos) << err(c);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);
  c.pool_model.tree_start = {0, 4};  // an empty last tree
  EXPECT_NE(err(c).find("pool_model.trees[1]"), std::string::npos) << err(c);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);
  c.variant_support = 1.0f;
  EXPECT_NE(err(c).find("variant_support must be 0"), std::string::npos) << err(c);
  c.variant_support = 0.0f;
  c.variants[0].rescore = false;
  EXPECT_NE(err(c).find("variants[0] has none"), std::string::npos) << err(c);
  c.variants[0].rescore = true;
  EXPECT_EQ(err(c), "");
  c.rescore = false;
  EXPECT_NE(err(c).find("needs the learned score"), std::string::npos) << err(c);
}

TEST(LocalizeScore, TreeMarginIsTheRawSum) {
  const PoolModel m = two_tree_model(3, 2);
  const float low[3] = {9, 9, 0.3f}, at[3] = {9, 9, 0.5f};
  EXPECT_FLOAT_EQ(ld::tree_margin(m, low), 0.1f + 1.0f + 0.25f);
  EXPECT_FLOAT_EQ(ld::tree_margin(m, at), 0.1f - 1.0f + 0.25f);
}

// A one-leaf ensemble: tree_margin() is `v` for every row.
PoolModel constant_model(int features, float v) {
  PoolModel m;
  m.features = features;
  m.tree_start = {0};
  PoolTreeNode leaf;
  leaf.value = v;
  m.nodes = {leaf};
  return m;
}

TEST(LocalizeScore, EdgeFeaturesReadStripsAcrossEachSide) {
  // A 20 x 20 map: anomaly = column index, error = row index, table = 1. The frame is twice the
  // map, so the box [10, 30) x [8, 28) in frame pixels is [5, 15) x [4, 14) in map pixels: 10 x 10,
  // strips one pixel deep.
  constexpr int kS = 20;
  std::vector<float> v[3];
  for (auto& m : v) m.resize(kS * kS);
  for (int y = 0; y < kS; ++y) {
    for (int x = 0; x < kS; ++x) {
      v[0][y * kS + x] = static_cast<float>(x);
      v[1][y * kS + x] = static_cast<float>(y);
      v[2][y * kS + x] = 1.0f;
    }
  }
  const std::size_t stride = (kS + 1) * (kS + 1);
  std::vector<double> sat(3 * stride);
  for (int m = 0; m < 3; ++m) ld::summed_area(v[m].data(), kS, sat.data() + m * stride);
  float f[kEdgeFeatures];
  ld::edge_features(sat.data(), stride, kS, box(10, 8, 20, 20, 0.5f), 40, 40, 0.5f, f);
  // Feature (side, strip, map) at (side * kEdgeStrips + strip) * 3 + map.
  auto at = [&](int side, int strip, int map) { return f[(side * kEdgeStrips + strip) * 3 + map]; };
  ASSERT_EQ(kEdgeStripOffsets[0], -0.3f);
  ASSERT_EQ(kEdgeStripOffsets[3], 0.0f);
  ASSERT_EQ(kEdgeStripOffsets[5], 0.2f);
  // Left side: strip 0 is column 5 - 3 = 2 over rows 4-13; strip 3 column 5; strip 5 column 7.
  EXPECT_FLOAT_EQ(at(0, 0, 0), 2.0f);
  EXPECT_FLOAT_EQ(at(0, 0, 1), 8.5f * 0.5f);  // the mean row, times inv_scale
  EXPECT_FLOAT_EQ(at(0, 0, 2), 1.0f);
  EXPECT_FLOAT_EQ(at(0, 3, 0), 5.0f);
  EXPECT_FLOAT_EQ(at(0, 5, 0), 7.0f);
  // Right side, mirrored: strip 0 is column 15 + 3 - 1 = 17, strip 3 column 14, strip 5 column 12.
  EXPECT_FLOAT_EQ(at(2, 0, 0), 17.0f);
  EXPECT_FLOAT_EQ(at(2, 3, 0), 14.0f);
  EXPECT_FLOAT_EQ(at(2, 5, 0), 12.0f);
  // Top: strip 0 is row 1 over columns 5-14; bottom: strip 0 row 16, strip 5 row 11.
  EXPECT_FLOAT_EQ(at(1, 0, 0), 9.5f);
  EXPECT_FLOAT_EQ(at(1, 0, 1), 1.0f * 0.5f);
  EXPECT_FLOAT_EQ(at(1, 3, 1), 4.0f * 0.5f);
  EXPECT_FLOAT_EQ(at(3, 0, 1), 16.0f * 0.5f);
  EXPECT_FLOAT_EQ(at(3, 5, 1), 11.0f * 0.5f);
  // A box at the map's left edge: its outside strips on that side lie off the map (-1).
  ld::edge_features(sat.data(), stride, kS, box(0, 8, 20, 20, 0.5f), 40, 40, 1.0f, f);
  for (int k = 0; k < 3; ++k)
    for (int m = 0; m < 3; ++m) EXPECT_EQ(at(0, k, m), -1.0f) << k << " " << m;
  EXPECT_FLOAT_EQ(at(0, 3, 0), 0.0f);   // column 0 itself
  EXPECT_FLOAT_EQ(at(2, 0, 0), 12.0f);  // the right side: column 10 + 3 - 1
}

TEST(LocalizeScore, ShiftEdgesMovesClampsAndClips) {
  Box b = box(100, 200, 100, 50, 0.5f);
  const float s1[4] = {0.1f, -0.2f, 0.9f, 0.0f};  // the right edge clamped to + kMaxEdgeShift
  ld::shift_edges(s1, 1000, 1000, &b);
  EXPECT_FLOAT_EQ(b.x, 110.0f);
  EXPECT_FLOAT_EQ(b.y, 190.0f);
  EXPECT_FLOAT_EQ(b.w, 200.0f + kMaxEdgeShift * 100.0f - 110.0f);
  EXPECT_FLOAT_EQ(b.h, 60.0f);
  EXPECT_EQ(b.score, 0.5f);
  // Clipped to the frame.
  Box c = box(10, 10, 100, 100, 0.5f);
  const float s2[4] = {-0.5f, -0.5f, 0.5f, 0.5f};
  ld::shift_edges(s2, 150, 1000, &c);
  EXPECT_FLOAT_EQ(c.x, 0.0f);
  EXPECT_FLOAT_EQ(c.y, 0.0f);
  EXPECT_FLOAT_EQ(c.w, 150.0f);
  EXPECT_FLOAT_EQ(c.h, 160.0f);
  // Edges that would cross: the box stays.
  Box d = box(10, 10, 100, 100, 0.5f);
  const float s3[4] = {0.5f, 0.0f, -0.5f, 0.0f};
  ld::shift_edges(s3, 1000, 1000, &d);
  EXPECT_FLOAT_EQ(d.x, 10.0f);
  EXPECT_FLOAT_EQ(d.w, 100.0f);
}

// The box refinement moves each pooled box by its four ensembles' predictions from its pool
// features and edge features, before the NMS; the scores stay the pool model's.
TEST(Localize, BoxRefinementMovesThePooledBoxes) {
  auto [m, both] = two_member_pool();
  Localizer plain = make(both, 64);
  Box ref[16], out[16];
  const int n = plain.run(m.out.data(), m.in.data(), 128, 128, ref);
  ASSERT_EQ(n, 2);
  // Constant shifts: every box grows by a tenth of its width to the left, a fifth of its height
  // at the bottom.
  const int nr = refine_feature_count(2);
  LocalizeConfig moved = both;
  // The pool model now scores the moved box: the same tree, on a row kMovedFeatures longer.
  moved.pool_model = two_tree_model(pool_model_feature_count(2, true), kPoolBaseFeatures + 1);
  moved.refine_model.resize(4);
  moved.refine_model[0] = constant_model(nr, -0.1f);
  moved.refine_model[1] = constant_model(nr, 0.0f);
  moved.refine_model[2] = constant_model(nr, 0.0f);
  moved.refine_model[3] = constant_model(nr, 0.2f);
  Localizer lm = make(moved, 64);
  ASSERT_EQ(lm.run(m.out.data(), m.in.data(), 128, 128, out), n);
  for (int i = 0; i < n; ++i) {
    EXPECT_FLOAT_EQ(out[i].x, std::max(0.0f, ref[i].x - 0.1f * ref[i].w)) << i;
    EXPECT_FLOAT_EQ(out[i].x + out[i].w, ref[i].x + ref[i].w) << i;
    EXPECT_FLOAT_EQ(out[i].y, ref[i].y) << i;
    EXPECT_FLOAT_EQ(out[i].h, 1.2f * ref[i].h) << i;
    EXPECT_EQ(out[i].score, ref[i].score) << i;
  }
  // A tree on an edge feature: the right edge moves out by a quarter of the width where the
  // strip just inside it (strip 3 of side 2) is anomalous, and by nothing elsewhere. Both boxes
  // end on their blobs' edges, so both move, and the pool is the same otherwise.
  LocalizeConfig split = moved;
  split.refine_model[0] = constant_model(nr, 0.0f);
  split.refine_model[3] = constant_model(nr, 0.0f);
  PoolModel& right = split.refine_model[2];
  right = two_tree_model(nr, pool_feature_count(2) + (2 * kEdgeStrips + 3) * 3 + 0);
  right.base_margin = 0.0f;
  right.nodes[1].value = 0.0f;   // feature < 0.5: no anomaly in the strip
  right.nodes[2].value = 0.25f;  // anomalous
  right.nodes[3].value = 0.0f;
  Localizer ls = make(split, 64);
  ASSERT_EQ(ls.run(m.out.data(), m.in.data(), 128, 128, out), n);
  for (int i = 0; i < n; ++i) {
    EXPECT_FLOAT_EQ(out[i].x, ref[i].x) << i;
    EXPECT_FLOAT_EQ(out[i].w, 1.25f * ref[i].w) << i;
  }
  // A second stage with the same trees reads the edge features of the moved box: the strip
  // inside the new right edge lies off the blob, so that edge stays (and an unconditional
  // second stage would have moved it again).
  LocalizeConfig two = split;
  for (int e = 0; e < 4; ++e) two.refine_model.push_back(split.refine_model[e]);
  Localizer l2 = make(two, 64);
  ASSERT_EQ(l2.run(m.out.data(), m.in.data(), 128, 128, out), n);
  for (int i = 0; i < n; ++i) EXPECT_FLOAT_EQ(out[i].w, 1.25f * ref[i].w) << i;
  LocalizeConfig again = two;
  again.refine_model[6] = constant_model(nr, 0.25f);
  Localizer la = make(again, 64);
  ASSERT_EQ(la.run(m.out.data(), m.in.data(), 128, 128, out), n);
  for (int i = 0; i < n; ++i) EXPECT_FLOAT_EQ(out[i].w, 1.25f * 1.25f * ref[i].w) << i;
  // The pool model sees the moved box: a tree on its left shift (-0.1 in `moved`) and one on
  // its bottom shift (+0.2), split at 0 instead of 0.5.
  const float hi = kTreeHi, lo = kTreeLo;
  for (int e : {0, 3}) {
    LocalizeConfig seen = moved;
    seen.pool_model =
        two_tree_model(pool_model_feature_count(2, true), refine_feature_count(2) + e);
    seen.pool_model.nodes[0].value = 0.0f;
    Localizer lv = make(seen, 64);
    ASSERT_EQ(lv.run(m.out.data(), m.in.data(), 128, 128, out), n);
    for (int i = 0; i < n; ++i) EXPECT_FLOAT_EQ(out[i].score, e == 0 ? hi : lo) << e << " " << i;
  }
  // And the moved box's edge features: strip 3 (on the edge) of the left side, now a tenth of
  // the width left of the blob, is quiet.
  LocalizeConfig edge = moved;
  edge.pool_model = two_tree_model(pool_model_feature_count(2, true),
                                   pool_feature_count(2) + (0 * kEdgeStrips + 3) * 3 + 0);
  Localizer le = make(edge, 64);
  ASSERT_EQ(le.run(m.out.data(), m.in.data(), 128, 128, out), n);
  for (int i = 0; i < n; ++i) EXPECT_FLOAT_EQ(out[i].score, hi) << i;
  edge.refine_model[0] = constant_model(nr, 0.0f);  // unmoved: the strip is on the blob
  Localizer le0 = make(edge, 64);
  ASSERT_EQ(le0.run(m.out.data(), m.in.data(), 128, 128, out), n);
  for (int i = 0; i < n; ++i) EXPECT_FLOAT_EQ(out[i].score, lo) << i;
}

TEST(Localize, BoxRefinementErrorsNameTheField) {
  LocalizeConfig base = small_config();
  base.rescore = true;
  base.variants.push_back(base);
  base.pool_model = two_tree_model(pool_model_feature_count(2, true), 0);
  auto err = [](const LocalizeConfig& c) {
    auto l = Localizer::configure(c, 32, 8);
    return l ? std::string() : l.error().message;
  };
  const int nr = refine_feature_count(2);
  LocalizeConfig c = base;
  c.refine_model.assign(8, constant_model(nr, 0.0f));  // two stages
  EXPECT_EQ(err(c), "");
  c.refine_model.resize(7);
  EXPECT_NE(err(c).find("LocalizeConfig.refine_model: expected 4 ensembles (left, top, right, "
                        "bottom) per stage, at most 4 stages, got 7"),
            std::string::npos)
      << err(c);
  c.refine_model.assign(4 * kMaxRefineStages + 4, constant_model(nr, 0.0f));
  EXPECT_NE(err(c).find("got 20 ensembles"), std::string::npos) << err(c);
  c.refine_model.assign(4, constant_model(nr, 0.0f));
  c.refine_model[3] = {};
  EXPECT_NE(err(c).find("refine_model[3]: expected a tree ensemble"), std::string::npos) << err(c);
  c.refine_model[3] = constant_model(nr - 1, 0.0f);
  EXPECT_NE(err(c).find("LocalizeConfig.refine_model[3].features: expected " + std::to_string(nr)),
            std::string::npos)
      << err(c);
  c.refine_model[3] = two_tree_model(nr, nr);  // a feature index past the row
  EXPECT_NE(err(c).find("refine_model[3].trees[0].node[0].feature"), std::string::npos) << err(c);
  c.refine_model[3] = constant_model(nr, NAN);
  EXPECT_NE(err(c).find("refine_model[3].trees[0].node[0].value"), std::string::npos) << err(c);
  c.refine_model[3] = constant_model(nr, 0.0f);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);  // a pool model for unmoved boxes
  EXPECT_NE(err(c).find("pool_model.features: expected " +
                        std::to_string(pool_model_feature_count(2, true)) + " (" +
                        std::to_string(kPoolBaseFeatures) + " + 2 pool members + " +
                        std::to_string(kMovedFeatures) + " of the moved box), got " +
                        std::to_string(pool_feature_count(2))),
            std::string::npos)
      << err(c);
  c.pool_model = {};
  EXPECT_NE(err(c).find("refine_model: needs the pool model"), std::string::npos) << err(c);
  c = base;
  c.variants[0].refine_model.assign(4, constant_model(nr, 0.0f));
  EXPECT_NE(err(c).find("variants[0]: a variant has no pool model, box refinement or ranking"),
            std::string::npos)
      << err(c);
}

TEST(LocalizeScore, RankFeaturesOfKnownBoxes) {
  // A holds B and C (disjoint parts); D is A cut short (IoU 0.9) and holds B and C too.
  const Box boxes[4] = {box(0, 0, 100, 100, 0.8f), box(0, 0, 40, 40, 0.6f),
                        box(60, 60, 40, 40, 0.5f), box(0, 0, 100, 90, 0.4f)};
  std::vector<float> f(4 * kRankFeatures, -7.0f);
  ld::rank_features(boxes, 4, 200.0f, 100.0f, f.data());
  auto at = [&](int i, int k) { return f[static_cast<std::size_t>(i) * kRankFeatures + k]; };
  ASSERT_EQ(kRankFeatures, 20);
  const float log_a = std::log(0.5f + 1e-6f), log_b = std::log(0.08f + 1e-6f),
              log_d = std::log(0.45f + 1e-6f);
  const struct {
    int box;
    float f[20];
  } want[3] = {
      // A: the top box; D overlaps it at IoU 0.9; its parts B and C (0.6 + 0.5) are disjoint.
      {0, {0.8f, 1, 0, 0.4f, 0, 0, 0, 0, 0, 0.6f, 1.1f, 0.5f, 0, 0, 0, 0, 0, log_a, 0.1f, 0}},
      // B: second; inside A (scored higher) and D; its leader is A (IoU 0.16, all of B inside);
      // both its containers split into B and C.
      {1, {0.6f, 0.75f,           0.1f,  0, 0, 0, 0, 0.8f, 0.1f, 0, 0, 0, 0.5f, 0.16f, 0.8f,
           1,    std::log(0.16f), log_b, 0, 0}},
      // D: last; A above it at IoU 0.9 is its near-duplicate and its leader; wider than high.
      {3, {0.4f, 0.5f, 0.3f, 0.8f, 0,    0, 0.1f,           0,     0,    0.6f,
           1.1f, 0.5f, 0,    0.9f, 0.8f, 1, std::log(0.9f), log_d, 0.1f, std::log(100.0f / 90.0f)}},
  };
  for (const auto& w : want) {
    for (int k = 0; k < kRankFeatures; ++k)
      EXPECT_NEAR(at(w.box, k), w.f[k], 1e-6f) << w.box << " " << kRankFeatureNames[k];
  }
  // Equal scores: the earlier box ranks first; one box alone ranks first against itself.
  const Box tie[2] = {box(0, 0, 10, 10, 0.5f), box(50, 50, 10, 10, 0.5f)};
  std::vector<float> g(2 * kRankFeatures);
  ld::rank_features(tie, 2, 200.0f, 100.0f, g.data());
  EXPECT_EQ(g[2], 0.0f);
  EXPECT_FLOAT_EQ(g[kRankFeatures + 2], 0.1f);
  EXPECT_EQ(g[kRankFeatures + 13], 0.0f);  // IoU 0: no leader
  ld::rank_features(tie, 1, 200.0f, 100.0f, g.data());
  EXPECT_EQ(g[1], 1.0f);
}

// The learned ranking scores the pooled boxes again from the pool model's scores around them.
// The pool model of PoolModelScoresThePooledBoxes (the configuration's boxes hi, the variant's
// lo), then one tree on dup_07 (the best score of another box at IoU > 0.7, split at 0.5): the
// configuration's shared box has the variant's copy (lo) on it and stays hi, the copy has the
// configuration's (hi) and falls to lo, and the variant's own box, with no near-duplicate, rises
// from lo to hi.
TEST(Localize, RankModelScoresThePooledBoxesAgain) {
  auto [m, both] = two_member_pool();
  both.variant_iou = 1.0f;  // keep all three
  const float hi = kTreeHi, lo = kTreeLo;
  ASSERT_LT(lo, 0.5f);
  ASSERT_GT(hi, 0.5f);
  Box out[16];
  Localizer l = make(both, 64);
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 128, 128, out), 3);
  EXPECT_FLOAT_EQ(out[1].score, lo);  // the variant's copy
  EXPECT_FLOAT_EQ(out[1].x, 4.0f);
  EXPECT_FLOAT_EQ(out[2].score, lo);  // the variant's own box, last
  EXPECT_FLOAT_EQ(out[2].x, 60.0f);
  LocalizeConfig ranked = both;
  ranked.rank_model = two_tree_model(kRankFeatures, 3);
  Localizer lr = make(ranked, 64);
  ASSERT_EQ(lr.run(m.out.data(), m.in.data(), 128, 128, out), 3);
  EXPECT_FLOAT_EQ(out[0].score, hi);
  EXPECT_FLOAT_EQ(out[0].x, 4.0f);
  EXPECT_FLOAT_EQ(out[1].score, hi);  // the variant's own box, risen
  EXPECT_FLOAT_EQ(out[1].x, 60.0f);
  EXPECT_FLOAT_EQ(out[2].score, lo);  // the copy, fallen
  EXPECT_FLOAT_EQ(out[2].x, 4.0f);
  // (On step 11's scores, 0.5 for every box, the configuration's box would have fallen too.)
}

TEST(Localize, RankModelErrorsNameTheField) {
  LocalizeConfig c = small_config();
  c.rescore = true;
  c.variants.push_back(c);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);
  auto err = [](const LocalizeConfig& x) {
    auto l = Localizer::configure(x, 32, 8);
    return l ? std::string() : l.error().message;
  };
  c.rank_model = two_tree_model(kRankFeatures, kRankFeatures - 1);
  EXPECT_EQ(err(c), "");
  c.rank_model = two_tree_model(kRankFeatures - 1, 0);
  EXPECT_NE(
      err(c).find("LocalizeConfig.rank_model.features: expected " + std::to_string(kRankFeatures) +
                  " ranking features, got " + std::to_string(kRankFeatures - 1)),
      std::string::npos)
      << err(c);
  c.rank_model = two_tree_model(kRankFeatures, kRankFeatures);  // past the row
  EXPECT_NE(err(c).find("rank_model.trees[0].node[0].feature"), std::string::npos) << err(c);
  c.rank_model = two_tree_model(kRankFeatures, 0);
  c.rank_model.nodes[2].value = NAN;
  EXPECT_NE(err(c).find("rank_model.trees[0].node[2].value"), std::string::npos) << err(c);
  c.rank_model = two_tree_model(kRankFeatures, 0);
  c.rank_model.tree_start.clear();
  EXPECT_NE(err(c).find("rank_model.nodes: nodes without trees"), std::string::npos) << err(c);
  c.rank_model = two_tree_model(kRankFeatures, 0);
  c.pool_model = {};
  EXPECT_NE(err(c).find("rank_model: needs the pool model"), std::string::npos) << err(c);
  c.pool_model = two_tree_model(pool_feature_count(2), 0);
  c.rank_model = {};
  c.variants[0].rank_model = two_tree_model(kRankFeatures, 0);
  EXPECT_NE(err(c).find("variants[0]: a variant has no pool model, box refinement or ranking"),
            std::string::npos)
      << err(c);
}

TEST(Localize, BoxFillIsComponentOverBoxPixels) {
  Maps m(64);
  m.disc(20, 20, 6);          // 113 pixels in a 13 x 13 box
  m.anomaly(40, 40, 50, 44);  // a full 10 x 4 rectangle
  Box boxes[16];
  Localizer l = make(small_config(), 64);
  ASSERT_EQ(l.run(m.out.data(), m.in.data(), 640, 640, boxes), 2);
  int disc = 0;
  for (int dy = -6; dy <= 6; ++dy)
    for (int dx = -6; dx <= 6; ++dx) disc += dx * dx + dy * dy <= 36;
  ASSERT_EQ(disc, 113);
  const Box& d = boxes[0].x == 140.0f ? boxes[0] : boxes[1];
  const Box& r = boxes[0].x == 140.0f ? boxes[1] : boxes[0];
  EXPECT_FLOAT_EQ(d.x, 140.0f);
  EXPECT_FLOAT_EQ(d.fill, 113.0f / 169.0f);
  EXPECT_FLOAT_EQ(r.fill, 1.0f);
}

TEST(LocalizeScore, SummedAreaTableAndBoxContext) {
  // A 6 x 6 map of known values: sums over rectangles read off the table.
  constexpr int kS = 6;
  float v[3][kS * kS];
  for (int y = 0; y < kS; ++y) {
    for (int x = 0; x < kS; ++x) {
      const bool inside = x >= 2 && x < 4 && y >= 2 && y < 4;
      v[0][y * kS + x] = static_cast<float>(x + 10 * y);
      v[1][y * kS + x] = inside ? 4.0f : 1.0f;
      v[2][y * kS + x] = x < 3 ? 1.0f : 0.0f;
    }
  }
  const std::size_t stride = (kS + 1) * (kS + 1);
  std::vector<double> sat(3 * stride, -1.0);
  for (int m = 0; m < 3; ++m) ld::summed_area(v[m], kS, sat.data() + m * stride);
  EXPECT_EQ(sat[0], 0.0);
  EXPECT_EQ(sat[kS], 0.0);                              // first row
  EXPECT_EQ(sat[1 * (kS + 1) + 2], 0.0 + 1.0);          // row 0, columns 0-1
  EXPECT_EQ(sat[2 * (kS + 1) + 2], 0 + 1 + 10 + 11.0);  // rows 0-1, columns 0-1
  double total = 0.0;
  for (float x : v[0]) total += x;
  EXPECT_EQ(sat[stride - 1], total);
  // The 2 x 2 box [2, 4) x [2, 4): grown by 1 on each side (max(1, round(2 / 4))) to [1, 5)^2.
  Box b;
  ld::box_context(sat.data(), stride, kS, 2, 2, 4, 4, 0.5f, &b);
  EXPECT_FLOAT_EQ(b.anomaly_in, (22 + 23 + 32 + 33) / 4.0f);
  double ring0 = 0.0;
  for (int y = 1; y < 5; ++y)
    for (int x = 1; x < 5; ++x)
      if (!(x >= 2 && x < 4 && y >= 2 && y < 4)) ring0 += x + 10 * y;
  EXPECT_FLOAT_EQ(b.anomaly_ring, static_cast<float>(ring0 / 12.0));
  EXPECT_FLOAT_EQ(b.recon_in, 4.0f * 0.5f);  // times inv_scale
  EXPECT_FLOAT_EQ(b.recon_ring, 1.0f * 0.5f);
  EXPECT_FLOAT_EQ(b.table_ring, 6.0f / 12.0f);  // columns 1, 2 of the ring: 2 + 2 + 2 pixels
  // Clipped at the map: the box [0, 4) x [0, 6) grows to [0, 5) x [0, 6) (rows: round(6 / 4) = 2,
  // clipped) -> the ring is column 4 only.
  ld::box_context(sat.data(), stride, kS, 0, 0, 4, 6, 1.0f, &b);
  double col4 = 0.0;
  for (int y = 0; y < kS; ++y) col4 += 4 + 10 * y;
  EXPECT_FLOAT_EQ(b.anomaly_ring, static_cast<float>(col4 / 6.0));
  EXPECT_FLOAT_EQ(b.table_ring, 0.0f);
  // The whole map: no ring, the inside stands in.
  ld::box_context(sat.data(), stride, kS, 0, 0, kS, kS, 1.0f, &b);
  EXPECT_FLOAT_EQ(b.anomaly_ring, b.anomaly_in);
  EXPECT_FLOAT_EQ(b.anomaly_in, static_cast<float>(total / 36.0));
}

TEST(Localize, BoxContextReadsTheMapsAroundTheBox) {
  // An anomalous 8 x 8 square with reconstruction error inside and a weaker anomaly beside it
  // (not table for x >= 40): the context fields are the maps' means over the box and its ring.
  Maps m(64);
  m.anomaly(10, 10, 18, 18);
  m.anomaly(18, 10, 20, 18, 0.0f);  // P 0.5 in the ring's right 2 columns (below threshold)
  m.recon(10, 10, 18, 18, 0.5f);
  m.fill(3, 40, 0, 64, 64, -10.0f);
  LocalizeConfig cfg = small_config();
  cfg.recon_scale = 0.25f;
  cfg.recon_threshold = 0.9f;
  Box boxes[16];
  Localizer l = make(cfg, 64);
  ASSERT_GE(l.run(m.out.data(), m.in.data(), 64, 64, boxes), 1);
  const Box& b = boxes[0];
  ASSERT_FLOAT_EQ(b.x, 10.0f);
  ASSERT_FLOAT_EQ(b.w, 8.0f);
  constexpr float kSigM10 = 1.0f - kSig10;
  EXPECT_NEAR(b.anomaly_in, kSig10, 1e-6);
  // The ring of [10, 18)^2 grown by 2: [8, 20)^2 minus the box, 144 - 64 = 80 pixels, 16 of them
  // at P 0.5.
  EXPECT_NEAR(b.anomaly_ring, (16 * 0.5 + 64 * kSigM10) / 80.0, 1e-6);
  EXPECT_NEAR(b.recon_in, 0.5 / 0.25, 1e-5);  // error over recon_scale, not clipped at 1
  EXPECT_NEAR(b.recon_ring, 0.0, 1e-6);
  EXPECT_NEAR(b.table_ring, kSig10, 1e-6);
  // A variant reads its configuration's tables: the pooled box carries the same fields.
  LocalizeConfig pooled_cfg = cfg;
  LocalizeConfig strict = cfg;
  strict.anomaly_threshold = 0.9f;
  pooled_cfg.variants.push_back(strict);
  pooled_cfg.variant_iou = 1.0f;
  Localizer lp = make(pooled_cfg, 64);
  Box pooled[16];
  const int np = lp.run(m.out.data(), m.in.data(), 64, 64, pooled);
  ASSERT_GE(np, 2);
  int same_box = 0;  // the configuration's and the variant's (variant_iou 1 keeps both)
  for (int i = 0; i < np; ++i) {
    if (pooled[i].x != b.x || pooled[i].w != b.w) continue;
    ++same_box;
    EXPECT_EQ(pooled[i].anomaly_ring, b.anomaly_ring);
    EXPECT_EQ(pooled[i].recon_in, b.recon_in);
    EXPECT_EQ(pooled[i].table_ring, b.table_ring);
  }
  EXPECT_GE(same_box, 2);
}

TEST(Localize, ConfigErrorsNameTheField) {
  LocalizeConfig cfg;
  cfg.connectivity = 6;
  auto l = Localizer::configure(cfg, 224, 8);
  ASSERT_FALSE(l);
  EXPECT_NE(l.error().message.find("LocalizeConfig.connectivity"), std::string::npos);
  EXPECT_NE(l.error().message.find("6"), std::string::npos);
  cfg = LocalizeConfig{};
  cfg.table_threshold = 1.5f;
  auto l2 = Localizer::configure(cfg, 224, 8);
  ASSERT_FALSE(l2);
  EXPECT_NE(l2.error().message.find("table_threshold"), std::string::npos);
  EXPECT_FALSE(Localizer::configure(LocalizeConfig{}, 0, 8));
  EXPECT_FALSE(Localizer::configure(LocalizeConfig{}, 224, 0));
}

TEST(Localize, NoHeapAllocationPerFrame) {
  const int s = 224;
  std::mt19937 rng(11);
  std::uniform_real_distribution<float> noise(-0.2f, 0.2f);
  std::vector<Maps> frames;
  for (int f = 0; f < 4; ++f) {
    Maps m(s);
    for (auto& v : m.out) v += noise(rng);
    for (int k = 0; k < 6; ++k) {
      const int x = 10 + 35 * k, y = 20 + 30 * f;
      m.anomaly(x, y, x + 12 + f, y + 20);
      m.recon(x + 2, y + 3, x + 16, y + 18, 1.5f);
    }
    frames.push_back(std::move(m));
  }
  for (int f = 0; f < 4; ++f) {  // touching pairs for the split (step 5b)
    frames[f].disc(30 + 10 * f, 180, 9);
    frames[f].disc(52 + 10 * f, 180, 9);
    frames[f].anomaly(36 + 10 * f, 179, 47 + 10 * f, 182);
  }
  LocalizeConfig cfg;
  cfg.use_mask_iou = true;  // exercises the intersection matrix too
  LocalizeConfig split = cfg;
  split.split_depth = 3;
  split.split_rise = 1;
  split.rescore = true;  // step 11 too: features, scores and the insertion sort
  split.rescore_bias = -1.0f;
  for (int k = 0; k < kRescoreFeatures; ++k) split.rescore_weight[k] = 0.1f * (k % 3) - 0.1f;
  // Step 12 too: the split configuration with two variants of its own.
  LocalizeConfig v1 = split, v2 = split;
  v1.anomaly_threshold = 0.8f;
  v2.split_depth = 0;
  v2.recon_threshold = 0.9f;
  LocalizeConfig pooled = split;
  pooled.variants = {v1, v2};
  pooled.variant_iou = 0.5f;
  pooled.variant_support = 1.5f;
  // And step 12 with a pool model (its trees on a few of the pool features).
  LocalizeConfig modelled = pooled;
  modelled.variant_support = 0.0f;
  modelled.variant_soft = 2.0f;
  modelled.pool_model = two_tree_model(pool_feature_count(3), 1);
  modelled.pool_model.nodes.push_back(modelled.pool_model.nodes[0]);
  modelled.pool_model.nodes.back().feature = kPoolOwnFeatures + 2;  // log_area of step 11
  modelled.pool_model.nodes.back().value = -6.0f;
  modelled.pool_model.nodes.push_back(modelled.pool_model.nodes[1]);
  modelled.pool_model.nodes.push_back(modelled.pool_model.nodes[2]);
  modelled.pool_model.tree_start.push_back(4);
  // And the box refinement (trees on an edge feature and on a pool feature).
  const int nr = refine_feature_count(3);
  modelled.pool_model.features = pool_model_feature_count(3, true);
  modelled.refine_model.resize(8);  // two stages
  for (int e = 0; e < 8; ++e) {
    PoolModel& r = modelled.refine_model[e];
    r = two_tree_model(nr, e % 2 ? 2 : pool_feature_count(3) + 5 * e);
    r.nodes[1].value = 0.05f * (e % 4 - 1.5f), r.nodes[2].value = -0.03f, r.base_margin = 0.0f;
  }
  // And the learned ranking (a tree on dup_07, one on leader_cover).
  modelled.rank_model = two_tree_model(kRankFeatures, 3);
  modelled.rank_model.nodes[3].feature = 15;
  modelled.rank_model.nodes[3].left = 1;
  modelled.rank_model.nodes.push_back(modelled.rank_model.nodes[1]);
  modelled.rank_model.nodes.push_back(modelled.rank_model.nodes[2]);
  Localizer l = make(cfg, s, 32);
  Localizer ls = make(split, s, 32);
  Localizer lp = make(pooled, s, 32);
  Localizer lm = make(modelled, s, 32);
  Box boxes[32], again[32];
  int total = 0, total_split = 0, total_pooled = 0, total_modelled = 0;
  bool same = true;
  // Runs `loc` twice on m: the box count, and whether both runs agree bit for bit.
  auto twice = [&](Localizer& loc, const Maps& m) {
    const int n = loc.run(m.out.data(), m.in.data(), 1920, 1440, boxes);
    const int n2 = loc.run(m.out.data(), m.in.data(), 1920, 1440, again);
    same = same && n == n2;
    for (int k = 0; same && k < n; ++k) {
      same = boxes[k].x == again[k].x && boxes[k].y == again[k].y && boxes[k].w == again[k].w &&
             boxes[k].h == again[k].h && boxes[k].score == again[k].score &&
             boxes[k].source == again[k].source;
    }
    return n;
  };
  testing::AllocCounter counter;
  for (int i = 0; i < 40; ++i) {
    const Maps& m = frames[i % frames.size()];
    total += l.run(m.out.data(), m.in.data(), 1920, 1440, boxes);
    total_split += twice(ls, m);
    total_pooled += twice(lp, m);
    total_modelled += twice(lm, m);
  }
  EXPECT_EQ(counter.allocations(), 0u);
  EXPECT_GT(total_pooled, 40);    // the pool found boxes on every frame
  EXPECT_GT(total_modelled, 40);  // with its learned scores too
  EXPECT_GT(total, 40);           // every frame found boxes
  EXPECT_GT(total_split, total);  // and the split found the pairs' halves
  EXPECT_TRUE(same);              // same maps -> same boxes, bit for bit
}

// --- crops --------------------------------------------------------------------------------------

CropConfig crop_config(CropBorder border, float dilation = 1.2f, bool square = true) {
  CropConfig c;
  c.border = border;
  c.dilation = dilation;
  c.square = square;
  return c;
}

TEST(CropRect, CentredDilatedSquare) {
  const Box b{100, 50, 40, 20, 1.0f, BoxSource::kMask};
  const CropRect r = crop_rect(b, 640, 480, crop_config(CropBorder::kPadMean));
  // side = 1.2 * max(40, 20) = 48 around the centre (120, 60).
  EXPECT_EQ(r.x0, 96);
  EXPECT_EQ(r.x1, 144);
  EXPECT_EQ(r.y0, 36);
  EXPECT_EQ(r.y1, 84);
}

TEST(CropRect, DilationWithoutSquarePadding) {
  const Box b{100, 50, 40, 20, 1.0f, BoxSource::kMask};
  const CropRect r = crop_rect(b, 640, 480, crop_config(CropBorder::kPadMean, 1.5f, false));
  EXPECT_EQ(r.x0, 90);  // 60 wide around 120
  EXPECT_EQ(r.x1, 150);
  EXPECT_EQ(r.y0, 45);  // 30 high around 60
  EXPECT_EQ(r.y1, 75);
}

TEST(CropRect, BorderPolicies) {
  const Box corner{0, 0, 40, 40, 1.0f, BoxSource::kMask};  // side 60 around (20, 20)
  CropRect r = crop_rect(corner, 640, 480, crop_config(CropBorder::kPadMean, 1.5f));
  EXPECT_EQ(r.x0, -10);
  EXPECT_EQ(r.y1, 50);
  r = crop_rect(corner, 640, 480, crop_config(CropBorder::kShift, 1.5f));
  EXPECT_EQ(r.x0, 0);
  EXPECT_EQ(r.x1, 60);
  EXPECT_EQ(r.y0, 0);
  EXPECT_EQ(r.y1, 60);
  r = crop_rect(corner, 640, 480, crop_config(CropBorder::kClip, 1.5f));
  EXPECT_EQ(r.x0, 0);
  EXPECT_EQ(r.x1, 50);
  EXPECT_EQ(r.y1, 50);
  // A box larger than the frame after dilation: kShift clips the axes where it cannot fit.
  const Box full{0, 0, 640, 480, 1.0f, BoxSource::kMask};
  r = crop_rect(full, 640, 480, crop_config(CropBorder::kShift));
  EXPECT_EQ(r.x0, 0);
  EXPECT_EQ(r.x1, 640);
  EXPECT_EQ(r.y1, 480);
  // A box partly outside the frame is clipped to it first.
  const Box out{600, 440, 100, 100, 1.0f, BoxSource::kMask};  // -> 40 x 40 at (600, 440)
  r = crop_rect(out, 640, 480, crop_config(CropBorder::kPadMean, 1.0f));
  EXPECT_EQ(r.x0, 600);
  EXPECT_EQ(r.x1, 640);
  EXPECT_EQ(r.y0, 440);
}

// Frame with R = 2x, G = 2y, B = 77 (128 x 128).
std::vector<std::uint8_t> gradient(int w, int h) {
  std::vector<std::uint8_t> img(static_cast<std::size_t>(w) * h * 3);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      std::uint8_t* p = &img[(static_cast<std::size_t>(y) * w + x) * 3];
      p[0] = static_cast<std::uint8_t>(2 * x);
      p[1] = static_cast<std::uint8_t>(2 * y);
      p[2] = 77;
    }
  }
  return img;
}

TEST(Cropper, GradientValuesMatchDirectComputation) {
  const int w = 128, h = 128, sc = 28;
  const auto img = gradient(w, h);
  const CropConfig cfg = crop_config(CropBorder::kClip, 1.0f);
  auto cr = Cropper::configure(cfg, 2, sc);
  ASSERT_TRUE(cr) << cr.error().message;
  // Crop [16, 72)^2: 56 -> 28 is an exact 2x shrink, so every output sample centre sits on a
  // half-integer source position 16 + 2 xx + 0.5 and the symmetric (normalised) cubic weights
  // reproduce the linear ramp: R = 2 (16 + 2 xx + 0.5) = 33 + 4 xx.
  const Box b{16, 16, 56, 56, 1.0f, BoxSource::kMask};
  std::vector<float> batch(2 * 3 * sc * sc, -99.0f);
  ASSERT_EQ(cr->run(img.data(), w, h, &b, 1, batch.data()), 1);
  const std::size_t plane = sc * sc;
  // One uint8 step of the 22-bit fixed-point arithmetic in normalised units, per channel.
  for (int yy = 2; yy < sc - 2; ++yy) {  // away from the crop edges, where taps are cut
    for (int xx = 2; xx < sc - 2; ++xx) {
      const float ref[3] = {33.0f + 4 * xx, 33.0f + 4 * yy, 77.0f};
      for (int c = 0; c < 3; ++c) {
        const float want = (ref[c] / 255.0f - cfg.mean[c]) / cfg.std[c];
        EXPECT_NEAR(batch[c * plane + yy * sc + xx], want, 1.01f / 255.0f / cfg.std[c])
            << c << " " << xx << "," << yy;
      }
    }
  }
  // The constant channel is exact everywhere (weights sum to 1 up to fixed-point rounding).
  for (std::size_t i = 0; i < plane; ++i) {
    EXPECT_FLOAT_EQ(batch[2 * plane + i], (77.0f / 255.0f - cfg.mean[2]) / cfg.std[2]);
  }
  // Nothing written past the one crop.
  EXPECT_EQ(batch[3 * plane], -99.0f);
}

TEST(Cropper, PadsOutsideTheFrameWithTheMeanColour) {
  const int w = 64, h = 48, sc = 16;
  std::vector<std::uint8_t> black(static_cast<std::size_t>(w) * h * 3, 0);
  const CropConfig cfg = crop_config(CropBorder::kPadMean, 2.0f);
  auto cr = Cropper::configure(cfg, 1, sc);
  ASSERT_TRUE(cr);
  const Box b{0, 0, 16, 16, 1.0f, BoxSource::kMask};  // crop [-8, 24)^2, half outside
  std::vector<float> batch(3 * sc * sc);
  ASSERT_EQ(cr->run(black.data(), w, h, &b, 1, batch.data()), 1);
  for (int c = 0; c < 3; ++c) {
    const float pad = std::round(255.0f * cfg.mean[c]);
    // Top-left output pixel: its taps are all outside the frame -> the pad colour.
    EXPECT_FLOAT_EQ(batch[c * sc * sc], (pad / 255.0f - cfg.mean[c]) / cfg.std[c]);
    EXPECT_NEAR(batch[c * sc * sc], 0.0f, 0.01f);  // the mean colour normalises to ~0
    // Bottom-right output pixel: inside the black frame.
    EXPECT_FLOAT_EQ(batch[c * sc * sc + sc * sc - 1], (0.0f - cfg.mean[c]) / cfg.std[c]);
  }
}

// A crop of a frame equals the same resize of the explicitly cut (and mean-padded) sub-image:
// checks the source offsets and the padding on a random image, for rectangles inside, across
// and outside the frame edges.
TEST(Cropper, EqualsResizeOfTheExplicitlyCutSubImage) {
  const int w = 97, h = 61, sc = 24;
  std::mt19937 rng(3);
  std::vector<std::uint8_t> img(static_cast<std::size_t>(w) * h * 3);
  for (auto& v : img) v = static_cast<std::uint8_t>(rng());
  const CropConfig cfg = crop_config(CropBorder::kPadMean, 1.3f);
  auto cr = Cropper::configure(cfg, 1, sc);
  ASSERT_TRUE(cr);
  CropConfig whole = crop_config(CropBorder::kClip, 1.0f, false);
  const Box cases[] = {{30, 20, 25, 15, 1, BoxSource::kMask},
                       {0, 5, 20, 50, 1, BoxSource::kMask},
                       {80, 45, 17, 16, 1, BoxSource::kMask},
                       {10, 0, 60, 61, 1, BoxSource::kMask}};
  for (const Box& b : cases) {
    const CropRect r = crop_rect(b, w, h, cfg);
    const int cw = r.x1 - r.x0, ch = r.y1 - r.y0;
    std::vector<std::uint8_t> sub(static_cast<std::size_t>(cw) * ch * 3);
    for (int y = 0; y < ch; ++y) {
      for (int x = 0; x < cw; ++x) {
        const int fx = r.x0 + x, fy = r.y0 + y;
        for (int c = 0; c < 3; ++c) {
          sub[(static_cast<std::size_t>(y) * cw + x) * 3 + c] =
              fx >= 0 && fy >= 0 && fx < w && fy < h
                  ? img[(static_cast<std::size_t>(fy) * w + fx) * 3 + c]
                  : static_cast<std::uint8_t>(std::lround(255.0 * cfg.mean[c]));
        }
      }
    }
    whole.max_frame_width = cw;
    whole.max_frame_height = ch;
    auto ref_cropper = Cropper::configure(whole, 1, sc);
    ASSERT_TRUE(ref_cropper);
    const Box all{0, 0, static_cast<float>(cw), static_cast<float>(ch), 1, BoxSource::kMask};
    std::vector<float> got(3 * sc * sc), want(3 * sc * sc);
    ASSERT_EQ(cr->run(img.data(), w, h, &b, 1, got.data()), 1);
    ASSERT_EQ(ref_cropper->run(sub.data(), cw, ch, &all, 1, want.data()), 1);
    EXPECT_EQ(got, want) << "rect " << r.x0 << "," << r.y0 << " " << cw << "x" << ch;
  }
}

TEST(Cropper, BatchCapAndInvalidFrames) {
  const int w = 32, h = 32, sc = 8;
  const auto img = gradient(w, h);
  CropConfig cfg = crop_config(CropBorder::kShift);
  cfg.max_frame_width = 64;
  cfg.max_frame_height = 64;
  auto cr = Cropper::configure(cfg, 2, sc);
  ASSERT_TRUE(cr);
  Box boxes[3] = {{1, 1, 8, 8, 1, BoxSource::kMask},
                  {10, 10, 8, 8, 1, BoxSource::kMask},
                  {20, 20, 8, 8, 1, BoxSource::kMask}};
  std::vector<float> batch(2 * 3 * sc * sc);
  EXPECT_EQ(cr->run(img.data(), w, h, boxes, 3, batch.data()), 2);
  EXPECT_EQ(cr->run(img.data(), 65, h, boxes, 3, batch.data()), -1);
  EXPECT_EQ(cr->run(img.data(), 0, h, boxes, 3, batch.data()), -1);
  EXPECT_EQ(cr->run(img.data(), w, h, boxes, 0, batch.data()), 0);
  cfg.dilation = 0.0f;
  auto bad = Cropper::configure(cfg, 2, sc);
  ASSERT_FALSE(bad);
  EXPECT_NE(bad.error().message.find("CropConfig.dilation"), std::string::npos);
}

TEST(Cropper, NoHeapAllocationPerFrame) {
  const int w = 1920, h = 1440, sc = 64;
  std::vector<std::uint8_t> img(static_cast<std::size_t>(w) * h * 3);
  std::mt19937 rng(5);
  for (auto& v : img) v = static_cast<std::uint8_t>(rng());
  auto cr = Cropper::configure(CropConfig{}, 4, sc);
  ASSERT_TRUE(cr);
  // Worst cases included: the whole frame (crop side 1.2 * 1920, padded) and a corner box.
  Box boxes[4] = {{0, 0, 1920, 1440, 1, BoxSource::kMask},
                  {1900, 1400, 20, 40, 1, BoxSource::kRecon},
                  {500, 300, 200, 120, 1, BoxSource::kMerged},
                  {10, 700, 3, 3, 1, BoxSource::kMask}};
  std::vector<float> batch(4 * 3 * sc * sc);
  int total = 0;
  testing::AllocCounter counter;
  for (int i = 0; i < 5; ++i) total += cr->run(img.data(), w, h, boxes, 4, batch.data());
  EXPECT_EQ(counter.allocations(), 0u);
  EXPECT_EQ(total, 20);
}

// PIL-exact bicubic squash against open_clip's Resize((64, 64)) on three non-square PNGs.
TEST(Cropper, MatchesPilBicubicSquashFixtures) {
  const fs::path dir = fs::path(ANOMNOVIC_FIXTURES_DIR) / "clip-vit" / "preprocess";
  if (!fs::exists(dir)) GTEST_SKIP() << "fixtures not found under " << dir.string();
  const struct {
    const char* png;
    const char* npy;
  } cases[] = {{"raw0_93x71.png", "raw0_squash64.npy"},
               {"raw1_40x130.png", "raw1_squash64.npy"},
               {"raw2_30x20.png", "raw2_squash64.npy"}};
  for (const auto& c : cases) {
    auto img = read_rgb((dir / c.png).string());
    ASSERT_TRUE(img) << img.error().message;
    auto ref = runtime::read_npy_f32((dir / c.npy).string());
    ASSERT_TRUE(ref) << ref.error().message;
    ASSERT_EQ(ref->data.size(), 3u * 64 * 64);
    CropConfig cfg = crop_config(CropBorder::kClip, 1.0f, false);  // the whole image, squashed
    auto cr = Cropper::configure(cfg, 1, 64);
    ASSERT_TRUE(cr);
    const Box b{
        0, 0, static_cast<float>(img->width), static_cast<float>(img->height), 1, BoxSource::kMask};
    std::vector<float> out(3 * 64 * 64);
    ASSERT_EQ(cr->run(img->pixels.data(), img->width, img->height, &b, 1, out.data()), 1);
    float max_diff = 0.0f;
    for (std::size_t i = 0; i < out.size(); ++i) {
      max_diff = std::max(max_diff, std::fabs(out[i] - ref->data[i]));
    }
    // Same fixed-point algorithm and float32 normalisation: exact up to float op order.
    EXPECT_LE(max_diff, 1e-6f) << c.png;
  }
}

}  // namespace
}  // namespace anomnovic::component
