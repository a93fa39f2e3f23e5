// kernel_tester.hpp: small shared helpers for the kernel tests.
//
// - test_seed(): the RNG seed of this run: $ANOMNOVIC_TEST_SEED if set, else a fixed default.
//   Tests print it (SCOPED_TRACE / RecordProperty) so any failure can be replayed.
// - fill_uniform(): seeded uniform fill (std::mt19937_64; the distribution is written out
//   here, not std::uniform_real_distribution, so values are the same on every libstdc++).
// - AlignedBuffer: a 64-byte aligned float buffer (scratch for kernels).
// - compare(): NMSE, max |abs| and max relative error of a float result against a reference
//   (float or double), plus the index of the worst element.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <random>
#include <vector>

namespace anomnovic::test {

inline std::uint64_t test_seed() {
  if (const char* env = std::getenv("ANOMNOVIC_TEST_SEED"); env != nullptr && *env != '\0') {
    return std::strtoull(env, nullptr, 0);
  }
  return 20240611u;
}

// Uniform in [lo, hi): 24 random bits scaled, so every value is exactly representable.
inline void fill_uniform(float* x, std::size_t n, std::mt19937_64& rng, float lo = -1.0f,
                         float hi = 1.0f) {
  for (std::size_t i = 0; i < n; ++i) {
    const double u = static_cast<double>(rng() >> 40) * (1.0 / 16777216.0);
    x[i] = static_cast<float>(lo + (hi - lo) * u);
  }
}
inline void fill_uniform(std::vector<float>& x, std::mt19937_64& rng, float lo = -1.0f,
                         float hi = 1.0f) {
  fill_uniform(x.data(), x.size(), rng, lo, hi);
}

class AlignedBuffer {
 public:
  AlignedBuffer() = default;
  explicit AlignedBuffer(std::size_t floats) { resize(floats); }
  void resize(std::size_t floats) {
    size_ = floats;
    const std::size_t bytes = ((floats == 0 ? 1 : floats) * sizeof(float) + 63) / 64 * 64;
    data_.reset(static_cast<float*>(std::aligned_alloc(64, bytes)));
  }
  float* data() { return data_.get(); }
  const float* data() const { return data_.get(); }
  std::size_t size() const { return size_; }

 private:
  struct Free {
    void operator()(float* p) const { std::free(p); }
  };
  std::unique_ptr<float, Free> data_;
  std::size_t size_ = 0;
};

struct ErrorStats {
  double nmse = 0.0;      // sum (got - want)^2 / sum want^2 (0 if both are 0)
  double max_abs = 0.0;   // max |got - want|
  double max_rel = 0.0;   // max |got - want| / max(|want|, floor)
  std::size_t worst = 0;  // index of the max_abs element
  bool finite = true;     // every got value is finite
};

template <typename Want>
ErrorStats compare(const float* got, const Want* want, std::size_t n, double rel_floor = 1e-6) {
  ErrorStats s;
  double num = 0.0;
  double den = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    const double g = got[i];
    const double w = static_cast<double>(want[i]);
    if (!std::isfinite(g)) s.finite = false;
    const double d = std::fabs(g - w);
    num += d * d;
    den += w * w;
    if (d > s.max_abs) {
      s.max_abs = d;
      s.worst = i;
    }
    const double r = d / std::fmax(std::fabs(w), rel_floor);
    if (r > s.max_rel) s.max_rel = r;
  }
  s.nmse = den > 0.0 ? num / den : num;
  return s;
}

}  // namespace anomnovic::test
