// patchify.cpp: image [C, H, W] (planar) -> patch rows [gh * gw, C * p * p], (c, ky, kx) order.
// `rows` is the whole output (as GemmParams::c is for gemm): output row r, r0 <= r < r1, is
// written at rows + r * C * p * p; other rows are not touched.
#include <cassert>
#include <cstddef>
#include <cstring>

#include "anomnovic/kernels/kernels.hpp"

namespace anomnovic::kernels {

void patchify_f32(const float* image, int channels, int height, int width, int patch, float* rows,
                  int r0, int r1) noexcept {
  assert(channels > 0 && patch > 0 && height % patch == 0 && width % patch == 0);
  const int grid_w = width / patch;
  assert(0 <= r0 && r0 <= r1 && r1 <= (height / patch) * grid_w);
  const std::size_t row_len = static_cast<std::size_t>(channels) * patch * patch;
  const std::size_t plane = static_cast<std::size_t>(height) * width;
  for (int r = r0; r < r1; ++r) {
    const int gy = r / grid_w;
    const int gx = r % grid_w;
    float* out = rows + static_cast<std::size_t>(r) * row_len;
    for (int c = 0; c < channels; ++c) {
      const float* src = image + c * plane + static_cast<std::size_t>(gy) * patch * width +
                         static_cast<std::size_t>(gx) * patch;
      for (int ky = 0; ky < patch; ++ky) {
        std::memcpy(out, src + static_cast<std::size_t>(ky) * width, patch * sizeof(float));
        out += patch;
      }
    }
  }
}

}  // namespace anomnovic::kernels
