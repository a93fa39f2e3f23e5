// test_frames.hpp: the small synthetic frame and the tiny random MAE that the pipeline and DDS
// tests share (one definition instead of a copy per test file).
#pragma once

#include <cstdint>
#include <random>
#include <vector>

#include "anomnovic/runtime/mae.hpp"

namespace anomnovic::testing {

// rgb8, row-major, w x h: noise (seeded) with a bright red block at x in (w/3, w/2),
// y in (h/3, h/2), which a random MAE with loose_localize() thresholds reports.
inline std::vector<std::uint8_t> blob_frame_rgb(int w, int h, unsigned seed) {
  std::vector<std::uint8_t> px(static_cast<std::size_t>(w) * h * 3);
  std::mt19937 rng(seed);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      std::uint8_t* p = &px[(static_cast<std::size_t>(y) * w + x) * 3];
      const bool blob = x > w / 3 && x < w / 2 && y > h / 3 && y < h / 2;
      p[0] = blob ? 250 : static_cast<std::uint8_t>(rng() % 64 + 96);
      p[1] = blob ? 20 : static_cast<std::uint8_t>(rng() % 64 + 96);
      p[2] = static_cast<std::uint8_t>(rng() % 64 + 80);
    }
  }
  return px;
}

// A 64 px MAE, patch 16, encoder and decoder one block of width 32 with 2 heads (write it with
// write_random_mae).
inline runtime::MaeConfig tiny_mae_config() {
  runtime::MaeConfig c;
  c.image_size = 64;
  c.patch_size = 16;
  c.enc_width = 32;
  c.enc_depth = 1;
  c.enc_heads = 2;
  c.dec_width = 32;
  c.dec_depth = 1;
  c.dec_heads = 2;
  return c;
}

// Thresholds loose enough that a random MAE yields boxes (L: component::LocalizeConfig; a
// template so that tests without the component library can include this header).
template <class L>
void loose_localize(L& l) {
  l.table_threshold = 0.3f;
  l.anomaly_threshold = 0.3f;
  l.recon_threshold = 0.3f;
  l.min_area = 4;
}

}  // namespace anomnovic::testing
