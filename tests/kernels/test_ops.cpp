// test_ops.cpp: layer_norm, softmax_rows, activation, add (every ISA the CPU has) and
// patchify_f32, against double-precision naive references and hand-computed values.
//
// Seed: ANOMNOVIC_TEST_SEED if set, else a fixed default; printed by every random test.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/kernels/kernels.hpp"

namespace anomnovic::kernels {
namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kSentinel = -12345.0f;  // written beyond `cols` to catch out-of-row writes

std::uint32_t test_seed() {
  const char* env = std::getenv("ANOMNOVIC_TEST_SEED");
  const std::uint32_t seed =
      env != nullptr ? static_cast<std::uint32_t>(std::strtoul(env, nullptr, 10)) : 20240611u;
  std::printf("[ seed     ] ANOMNOVIC_TEST_SEED=%u\n", seed);
  return seed;
}

std::vector<float> uniform(std::mt19937& rng, std::size_t n, float lo, float hi) {
  std::uniform_real_distribution<float> dist(lo, hi);
  std::vector<float> v(n);
  for (float& x : v) x = dist(rng);
  return v;
}

const int kCols[] = {1, 15, 16, 17, 31, 32, 33, 64, 512, 768, 1280};

class OpsTest : public ::testing::TestWithParam<Isa> {
 protected:
  void SetUp() override {
    if (!isa_supported(GetParam())) GTEST_SKIP() << to_string(GetParam()) << " not supported";
    sut_ = &kernel_table(GetParam());
  }
  const KernelTable* sut_ = nullptr;
};

// --- layer_norm ---------------------------------------------------------------------------

void layer_norm_double(const float* x, int cols, const float* gamma, const float* beta, float eps,
                       double* y) {
  double mean = 0.0;
  for (int c = 0; c < cols; ++c) mean += x[c];
  mean /= cols;
  double var = 0.0;
  for (int c = 0; c < cols; ++c) var += (x[c] - mean) * (x[c] - mean);
  var /= cols;
  const double rstd = 1.0 / std::sqrt(var + eps);
  for (int c = 0; c < cols; ++c) y[c] = (x[c] - mean) * rstd * gamma[c] + (beta ? beta[c] : 0.0);
}

// Runs layer_norm on rows of `cols` (ld = cols + 3) and checks against double. Tolerance:
// |err| <= 1e-6 * (|y| + |gamma|): the normalised value carries a few f32 roundings (mean
// correction, rstd, the multiply and FMA), each <= 6e-8 relative to |t * gamma| and |beta|.
void check_layer_norm(const KernelTable& t, std::mt19937& rng, int rows, int cols, bool with_beta,
                      bool in_place, float offset, float spread) {
  const std::ptrdiff_t ld = cols + 3;
  std::vector<float> x(rows * ld, kSentinel);
  for (int r = 0; r < rows; ++r) {
    const std::vector<float> row = uniform(rng, cols, offset - spread, offset + spread);
    std::copy(row.begin(), row.end(), x.begin() + r * ld);
  }
  const std::vector<float> gamma = uniform(rng, cols, 0.5f, 1.5f);
  const std::vector<float> beta = uniform(rng, cols, -1.0f, 1.0f);
  const float eps = 1e-6f;
  std::vector<float> y(rows * ld, kSentinel);
  float* out = in_place ? x.data() : y.data();
  const std::vector<float> x0 = x;
  t.layer_norm(x.data(), ld, out, ld, rows, cols, gamma.data(), with_beta ? beta.data() : nullptr,
               eps);
  std::vector<double> want(cols);
  for (int r = 0; r < rows; ++r) {
    layer_norm_double(x0.data() + r * ld, cols, gamma.data(), with_beta ? beta.data() : nullptr,
                      eps, want.data());
    for (int c = 0; c < cols; ++c) {
      const double tol = 1e-6 * (std::fabs(want[c]) + gamma[c]);
      ASSERT_NEAR(out[r * ld + c], want[c], tol)
          << "row " << r << " col " << c << " cols " << cols << " beta " << with_beta;
    }
    for (std::ptrdiff_t c = cols; c < ld; ++c) ASSERT_EQ(out[r * ld + c], kSentinel) << c;
  }
}

TEST_P(OpsTest, LayerNormMatchesDoubleAtEdgeSizes) {
  std::mt19937 rng(test_seed());
  for (int cols : kCols) {
    for (int rows = 1; rows <= 5; ++rows) {
      for (bool with_beta : {false, true}) {
        check_layer_norm(*sut_, rng, rows, cols, with_beta, /*in_place=*/rows == 3, 0.3f, 2.0f);
      }
    }
  }
}

// A large common offset breaks a one-pass E[x^2] - E[x]^2 and a naive f32 mean.
TEST_P(OpsTest, LayerNormIsAccurateWithLargeMean) {
  std::mt19937 rng(test_seed());
  for (int cols : {17, 768, 1280})
    check_layer_norm(*sut_, rng, 2, cols, true, false, 1000.0f, 1.0f);
}

TEST_P(OpsTest, LayerNormOfConstantRowIsBeta) {
  const int cols = 33;
  std::vector<float> x(cols, 7.25f), y(cols), gamma(cols, 2.0f), beta(cols);
  for (int c = 0; c < cols; ++c) beta[c] = 0.5f * c;
  sut_->layer_norm(x.data(), cols, y.data(), cols, 1, cols, gamma.data(), beta.data(), 1e-5f);
  for (int c = 0; c < cols; ++c) EXPECT_EQ(y[c], beta[c]) << c;  // var 0: (x - mean) is 0
}

// --- softmax_rows -------------------------------------------------------------------------

void softmax_double(const float* x, int cols, double* y) {
  double max = -std::numeric_limits<double>::infinity();
  for (int c = 0; c < cols; ++c) max = std::max(max, static_cast<double>(x[c]));
  if (max == -std::numeric_limits<double>::infinity()) {
    std::fill(y, y + cols, 0.0);
    return;
  }
  double sum = 0.0;
  for (int c = 0; c < cols; ++c) sum += (y[c] = std::exp(x[c] - max));
  for (int c = 0; c < cols; ++c) y[c] /= sum;
}

// Tolerance: |err| <= 1.5e-6 * y + 1e-30. exp is ~2 ulp; f32 x - max adds |x - max| * 6e-8
// relative (above 1e-6 only where y < 1e-30); the f32 sum and reciprocal add a few ulp more.
// Masked (-inf) entries must be exactly 0.
void check_softmax(const KernelTable& t, std::mt19937& rng, int rows, int cols, float spread,
                   double mask_prob) {
  const std::ptrdiff_t ld = cols + 5;
  std::vector<float> x(rows * ld, kSentinel);
  std::bernoulli_distribution masked(mask_prob);
  for (int r = 0; r < rows; ++r) {
    const std::vector<float> row = uniform(rng, cols, -spread, spread);
    for (int c = 0; c < cols; ++c) x[r * ld + c] = masked(rng) ? -kInf : row[c];
  }
  const std::vector<float> x0 = x;
  t.softmax_rows(x.data(), ld, rows, cols);
  std::vector<double> want(cols);
  for (int r = 0; r < rows; ++r) {
    softmax_double(x0.data() + r * ld, cols, want.data());
    for (int c = 0; c < cols; ++c) {
      const float got = x[r * ld + c];
      if (x0[r * ld + c] == -kInf) {
        ASSERT_EQ(got, 0.0f) << "masked entry, row " << r << " col " << c;
      } else {
        ASSERT_NEAR(got, want[c], 1.5e-6 * want[c] + 1e-30)
            << "row " << r << " col " << c << " cols " << cols << " spread " << spread;
      }
    }
    for (std::ptrdiff_t c = cols; c < ld; ++c) ASSERT_EQ(x[r * ld + c], kSentinel) << c;
  }
}

TEST_P(OpsTest, SoftmaxMatchesDoubleAtEdgeSizes) {
  std::mt19937 rng(test_seed());
  for (int cols : kCols) {
    for (int rows = 1; rows <= 5; ++rows) check_softmax(*sut_, rng, rows, cols, 8.0f, 0.0);
  }
}

TEST_P(OpsTest, SoftmaxGivesExactZeroForMaskedEntries) {
  std::mt19937 rng(test_seed());
  for (int cols : kCols) check_softmax(*sut_, rng, 3, cols, 8.0f, 0.4);
}

TEST_P(OpsTest, SoftmaxIsStableForLargeMagnitudes) {
  std::mt19937 rng(test_seed());
  for (int cols : {1, 17, 197, 730}) {
    check_softmax(*sut_, rng, 2, cols, 100.0f, 0.1);
    check_softmax(*sut_, rng, 2, cols, 3e4f, 0.0);
  }
  // Huge equal values: no overflow, uniform result.
  std::vector<float> x(17, 3e38f);
  sut_->softmax_rows(x.data(), 17, 1, 17);
  for (float v : x) EXPECT_NEAR(v, 1.0 / 17, 1e-7);
}

// Documented choice: a fully masked row (all -inf) becomes all zeros, not NaN.
TEST_P(OpsTest, SoftmaxOfFullyMaskedRowIsZero) {
  for (int cols : {1, 16, 33}) {
    std::vector<float> x(2 * cols, -kInf);
    x[cols] = 1.0f;  // second row has one visible entry
    sut_->softmax_rows(x.data(), cols, 2, cols);
    for (int c = 0; c < cols; ++c) EXPECT_EQ(x[c], 0.0f) << c;
    EXPECT_EQ(x[cols], 1.0f);
    for (int c = 1; c < cols; ++c) EXPECT_EQ(x[cols + c], 0.0f) << c;
  }
}

TEST_P(OpsTest, RowOpsDoNotDependOnOtherRows) {
  std::mt19937 rng(test_seed());
  const int rows = 5, cols = 197;
  const std::vector<float> x = uniform(rng, rows * cols, -4.0f, 4.0f);
  const std::vector<float> gamma = uniform(rng, cols, 0.5f, 1.5f);
  std::vector<float> block = x, ln_block(rows * cols);
  sut_->softmax_rows(block.data(), cols, rows, cols);
  sut_->layer_norm(x.data(), cols, ln_block.data(), cols, rows, cols, gamma.data(), nullptr, 1e-5f);
  for (int r = 0; r < rows; ++r) {
    std::vector<float> one(x.begin() + r * cols, x.begin() + (r + 1) * cols), ln_one(cols);
    sut_->layer_norm(one.data(), cols, ln_one.data(), cols, 1, cols, gamma.data(), nullptr, 1e-5f);
    sut_->softmax_rows(one.data(), cols, 1, cols);
    for (int c = 0; c < cols; ++c) {
      ASSERT_EQ(one[c], block[r * cols + c]) << r << "," << c;
      ASSERT_EQ(ln_one[c], ln_block[r * cols + c]) << r << "," << c;
    }
  }
}

// --- activation ---------------------------------------------------------------------------

std::vector<float> activation_inputs(std::mt19937& rng) {
  std::vector<float> x = {0.0f,   -0.0f, 1e-30f, -1e-30f, 1e-7f,   -1e-7f, 0.5f,  -0.5f,  1.0f,
                          -1.0f,  2.0f,  -2.0f,  3.0f,    -3.0f,   4.0f,   -4.0f, 5.0f,   -5.0f,
                          5.7f,   -5.7f, 8.0f,   -8.0f,   10.0f,   -10.0f, 20.0f, -20.0f, 51.0f,
                          -51.0f, 88.0f, -88.0f, 100.0f,  -100.0f, 1e4f,   -1e4f, 1e30f,  -1e30f};
  for (int i = -12000; i <= 12000; i += 7) x.push_back(i * 1e-3f);  // dense grid on [-12, 12]
  const std::vector<float> r = uniform(rng, 1001, -30.0f, 30.0f);   // 1001: odd length tail
  x.insert(x.end(), r.begin(), r.end());
  return x;
}

// GELU tolerance: |err| <= 2.5 (4 + x^2) 1.2e-7 |y| + 1e-30. The f32 argument x / sqrt 2 is
// rounded (6e-8 relative), which moves erfc(|z|) for x < 0 by a relative x^2 * 6e-8; erf/erfc
// themselves are good to a few ulp. Below x = -11.5, |y| < 1e-30 and f32 exp underflows.
TEST_P(OpsTest, GeluMatchesDoubleErf) {
  std::mt19937 rng(test_seed());
  std::vector<float> x = activation_inputs(rng);
  const std::vector<float> x0 = x;
  sut_->activation(x.data(), x.size(), Activation::kGelu);
  for (std::size_t i = 0; i < x.size(); ++i) {
    const double xi = x0[i];
    const double want = 0.5 * xi * std::erfc(-xi / std::sqrt(2.0));
    const double tol = 2.5 * (4.0 + xi * xi) * 1.2e-7 * std::fabs(want) + 1e-30;
    ASSERT_NEAR(x[i], want, tol) << "x = " << x0[i];
  }
}

// QuickGELU tolerance: |err| <= (4 + |1.702 x|) 1.2e-7 |y| + 5e-39 |x|. exp(-1.702 x) is
// ~2 ulp but its argument is rounded to f32 first (relative error grows with |x|); the
// division adds 1 ulp. The SIMD exp clamps its argument at 88.3 (AVX2) or 88.7, so for x < -52 the
// result is x / 2.2e38 or x / 3.3e38 instead of ~0. The double reference uses the f32
// constant 1.702f, as torch does.
TEST_P(OpsTest, QuickGeluMatchesDouble) {
  std::mt19937 rng(test_seed());
  std::vector<float> x = activation_inputs(rng);
  const std::vector<float> x0 = x;
  sut_->activation(x.data(), x.size(), Activation::kQuickGelu);
  const double a = 1.702f;
  for (std::size_t i = 0; i < x.size(); ++i) {
    const double xi = x0[i];
    const double want = xi / (1.0 + std::exp(-a * xi));
    const double tol = (4.0 + std::fabs(a * xi)) * 1.2e-7 * std::fabs(want) + 5e-39 * std::fabs(xi);
    ASSERT_NEAR(x[i], want, tol) << "x = " << x0[i];
  }
}

TEST_P(OpsTest, ActivationNoneLeavesDataUntouched) {
  std::mt19937 rng(test_seed());
  std::vector<float> x = uniform(rng, 37, -3.0f, 3.0f);
  const std::vector<float> x0 = x;
  sut_->activation(x.data(), x.size(), Activation::kNone);
  EXPECT_EQ(x, x0);
}

TEST_P(OpsTest, ActivationTouchesOnlyNFloats) {
  for (Activation act : {Activation::kGelu, Activation::kQuickGelu}) {
    for (std::size_t n : {1u, 7u, 15u, 16u, 17u, 33u}) {
      std::vector<float> x(n + 4, 1.0f);
      sut_->activation(x.data(), n, act);
      for (std::size_t i = n; i < x.size(); ++i) ASSERT_EQ(x[i], 1.0f) << n;
      ASSERT_NE(x[n - 1], 1.0f);
    }
  }
}

// --- add ----------------------------------------------------------------------------------

TEST_P(OpsTest, AddIsExactAndMayWorkInPlace) {  // f32 addition is correctly rounded: exact
  std::mt19937 rng(test_seed());
  for (std::size_t n : {1u, 7u, 15u, 16u, 17u, 31u, 33u, 768u, 1001u}) {
    const std::vector<float> x = uniform(rng, n, -100.0f, 100.0f);
    const std::vector<float> b = uniform(rng, n, -1.0f, 1.0f);
    std::vector<float> y(n + 1, kSentinel), inplace = x;
    sut_->add(x.data(), b.data(), y.data(), n);
    sut_->add(inplace.data(), b.data(), inplace.data(), n);
    for (std::size_t i = 0; i < n; ++i) {
      ASSERT_EQ(y[i], x[i] + b[i]) << i;
      ASSERT_EQ(inplace[i], x[i] + b[i]) << i;
    }
    EXPECT_EQ(y[n], kSentinel);
  }
}

std::string isa_name(const ::testing::TestParamInfo<Isa>& info) { return to_string(info.param); }

INSTANTIATE_TEST_SUITE_P(AllIsas, OpsTest, ::testing::ValuesIn(kAllIsas), isa_name);

// --- reference path against hand-computed values --------------------------------------------

const KernelTable& ref_table() { return kernel_table(Isa::kScalar); }

TEST(OpsRefTest, LayerNormMatchesHandComputedValues) {
  // x = 1..4: mean 2.5, biased var 1.25, (x - 2.5) / sqrt(1.25) = +-0.4472135955, +-1.3416407865
  const float x[4] = {1, 2, 3, 4}, gamma[4] = {1, 1, 2, 2}, beta[4] = {0, 0, 1, -1};
  float y[4];
  ref_table().layer_norm(x, 4, y, 4, 1, 4, gamma, nullptr, 0.0f);
  EXPECT_FLOAT_EQ(y[0], -1.3416407865f);
  EXPECT_FLOAT_EQ(y[1], -0.4472135955f);
  EXPECT_FLOAT_EQ(y[2], 0.8944271910f);
  EXPECT_FLOAT_EQ(y[3], 2.6832815730f);
  ref_table().layer_norm(x, 4, y, 4, 1, 4, gamma, beta, 0.0f);
  EXPECT_FLOAT_EQ(y[2], 1.8944271910f);
  EXPECT_FLOAT_EQ(y[3], 1.6832815730f);
  // eps = 0.75: 1 / sqrt(1.25 + 0.75) = 1 / sqrt 2
  ref_table().layer_norm(x, 4, y, 4, 1, 4, gamma, nullptr, 0.75f);
  EXPECT_FLOAT_EQ(y[0], -1.0606601718f);
}

TEST(OpsRefTest, SoftmaxMatchesHandComputedValues) {
  float x[6] = {0.0f, std::log(2.0f), std::log(3.0f), 5.0f, -kInf, 5.0f};
  ref_table().softmax_rows(x, 3, 2, 3);
  EXPECT_FLOAT_EQ(x[0], 1.0f / 6);
  EXPECT_FLOAT_EQ(x[1], 2.0f / 6);
  EXPECT_FLOAT_EQ(x[2], 3.0f / 6);
  EXPECT_EQ(x[3], 0.5f);
  EXPECT_EQ(x[4], 0.0f);
  EXPECT_EQ(x[5], 0.5f);
}

TEST(OpsRefTest, ActivationsMatchHandComputedValues) {
  // gelu(x) = x Phi(x): Phi(1) = 0.841344746, Phi(-1) = 0.158655254, Phi(3) = 0.998650102
  float g[4] = {0.0f, 1.0f, -1.0f, 3.0f};
  ref_table().activation(g, 4, Activation::kGelu);
  EXPECT_EQ(g[0], 0.0f);
  EXPECT_FLOAT_EQ(g[1], 0.8413447461f);
  EXPECT_FLOAT_EQ(g[2], -0.1586552539f);
  EXPECT_FLOAT_EQ(g[3], 2.9959503060f);
  // quick_gelu(x) = x / (1 + exp(-1.702 x)): 1 / (1 + e^-1.702) = 0.8457958, -2 / (1 + e^3.404)
  float q[3] = {0.0f, 1.0f, -2.0f};
  ref_table().activation(q, 3, Activation::kQuickGelu);
  EXPECT_EQ(q[0], 0.0f);
  EXPECT_FLOAT_EQ(q[1], 0.8457957659f);
  EXPECT_FLOAT_EQ(q[2], -0.0643413769f);
}

// --- patchify -----------------------------------------------------------------------------

TEST(PatchifyTest, SmallImageMatchesHandLayout) {
  // C = 2, H = 4, W = 6, p = 2: grid 2 x 3, rows of 2 * 2 * 2 = 8; image value = c*100 + y*10 + x
  const int channels = 2, height = 4, width = 6, patch = 2;
  std::vector<float> image(channels * height * width);
  for (int c = 0; c < channels; ++c)
    for (int y = 0; y < height; ++y)
      for (int x = 0; x < width; ++x) image[(c * height + y) * width + x] = c * 100 + y * 10 + x;
  std::vector<float> rows(6 * 8, kSentinel);
  patchify_f32(image.data(), channels, height, width, patch, rows.data(), 0, 6);
  // patch r = 4: gy = 1, gx = 1 -> pixels y in {2, 3}, x in {2, 3}
  const float want4[8] = {22, 23, 32, 33, 122, 123, 132, 133};
  for (int i = 0; i < 8; ++i) EXPECT_EQ(rows[4 * 8 + i], want4[i]) << i;
  const float want2[8] = {4, 5, 14, 15, 104, 105, 114, 115};  // gy = 0, gx = 2
  for (int i = 0; i < 8; ++i) EXPECT_EQ(rows[2 * 8 + i], want2[i]) << i;
}

TEST(PatchifyTest, RowRangeWritesOnlyItsRowsInConvWeightOrder) {
  const int channels = 5, height = 32, width = 48, patch = 16, grid_w = 3, n_rows = 6;
  const int row_len = channels * patch * patch;
  std::vector<float> image(channels * height * width);
  for (std::size_t i = 0; i < image.size(); ++i) image[i] = static_cast<float>(i);
  std::vector<float> rows(n_rows * row_len, kSentinel);
  patchify_f32(image.data(), channels, height, width, patch, rows.data(), 2, 5);
  for (int r = 0; r < n_rows; ++r) {
    for (int c = 0; c < channels; ++c)
      for (int ky = 0; ky < patch; ++ky)
        for (int kx = 0; kx < patch; ++kx) {
          const int y = (r / grid_w) * patch + ky, x = (r % grid_w) * patch + kx;
          const float want = (r >= 2 && r < 5) ? image[(c * height + y) * width + x] : kSentinel;
          ASSERT_EQ(rows[r * row_len + (c * patch + ky) * patch + kx], want)
              << "r " << r << " c " << c << " ky " << ky << " kx " << kx;
        }
  }
}

}  // namespace
}  // namespace anomnovic::kernels
