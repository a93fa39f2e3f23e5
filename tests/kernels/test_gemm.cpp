// test_gemm.cpp: the f32 GEMM of every ISA this CPU supports, against a double-precision
// naive reference and against the scalar reference table, at tile-edge shapes, with every
// epilogue, both packings, and tiled-vs-whole bit identity.
//
// Tolerance (per element, u = 2^-24): with S = sum_k |a_k b_k| + |bias|,
//   |got - exact| <= L * 2 (k + 1) u S + 4e-7 |v| + 2e-6 |act(v)| + 2 u (|act(v)| + |res|)
// - 2 (k + 1) u S: a sequential f32 sum of k products bounds its error by k u S with fused
//   multiply-adds and by 2 k u S with separate multiply and add (the scalar ref); +1 for the
//   bias add. This is the worst case (real errors are ~sqrt(k) u S), yet a missing, doubled
//   or misplaced term costs ~S / k, far above it for the k used here (<= 768).
// - L = 1.13 bounds |act'| (GELU: 1.129, QuickGELU: 1.1), so input error is scaled by it.
// - 4e-7 |v| + 2e-6 |act(v)|: the activation's own error (erf approximation ~1.5e-7 absolute,
//   times 0.5 |v|; exp argument rounding for QuickGELU ~1.3e-6 relative at large |v|).
// - 2 u (...): rounding of the activation output and of the residual add.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/kernels/kernels.hpp"
#include "kernel_tester.hpp"

namespace anomnovic::kernels {
namespace {

using test::AlignedBuffer;
using test::fill_uniform;

constexpr double kU = 1.0 / 16777216.0;  // 2^-24

double act_double(double v, Activation act) {
  switch (act) {
    case Activation::kNone:
      return v;
    case Activation::kGelu:
      return 0.5 * v * std::erfc(-v / std::sqrt(2.0));
    case Activation::kQuickGelu:
      return v / (1.0 + std::exp(-1.702 * v));
  }
  return v;
}

enum class Residual { kNone, kSeparate, kAliasC };

struct Problem {
  int m = 1, n = 1, k = 1;
  int pad = 0;  // extra leading-dimension elements for a, c and residual
  bool bias = false;
  Activation act = Activation::kNone;
  Residual residual = Residual::kNone;
};

std::string describe(const Problem& p) {
  return "m=" + std::to_string(p.m) + " n=" + std::to_string(p.n) + " k=" + std::to_string(p.k) +
         " pad=" + std::to_string(p.pad) + " bias=" + std::to_string(p.bias) +
         " act=" + std::to_string(static_cast<int>(p.act)) +
         " residual=" + std::to_string(static_cast<int>(p.residual));
}

// Inputs of one problem: A [m, lda], W [n, k] (nn.Linear layout), bias [n], residual/c [m, ldc].
struct Inputs {
  Problem prob;
  std::ptrdiff_t lda = 0, ldc = 0;
  std::vector<float> a, w, bias, residual;

  Inputs(const Problem& p, std::mt19937_64& rng) : prob(p) {
    lda = p.k + p.pad;
    ldc = p.n + p.pad;
    a.resize(static_cast<std::size_t>(p.m) * lda);
    w.resize(static_cast<std::size_t>(p.n) * p.k);
    bias.resize(p.n);
    residual.resize(static_cast<std::size_t>(p.m) * ldc);
    fill_uniform(a, rng);
    fill_uniform(w, rng);
    fill_uniform(bias, rng);
    fill_uniform(residual, rng, -2.0f, 2.0f);
  }
};

// Runs table t on the inputs over the given tiles; returns c as [m, ldc] (pad lanes keep the
// sentinel value so that writes outside [0, n) are caught).
struct Tile {
  int m0, m1, n0, n1;
};
constexpr float kSentinel = -12345.0f;

std::vector<float> run_gemm(const KernelTable& t, const Inputs& in, const std::vector<Tile>& tiles,
                            bool pack_nn = false) {
  const Problem& p = in.prob;
  std::vector<float> packed(t.gemm_packed_floats(p.n, p.k));
  if (pack_nn) {
    const std::ptrdiff_t ldb = p.n + 3;
    std::vector<float> b(static_cast<std::size_t>(p.k) * ldb, 7.0f);
    for (int j = 0; j < p.n; ++j)
      for (int kk = 0; kk < p.k; ++kk)
        b[kk * ldb + j] = in.w[static_cast<std::size_t>(j) * p.k + kk];
    t.gemm_pack_nn(b.data(), p.k, p.n, ldb, packed.data());
  } else {
    t.gemm_pack_nt(in.w.data(), p.n, p.k, p.k, packed.data());
  }
  std::vector<float> c(static_cast<std::size_t>(p.m) * in.ldc, kSentinel);
  std::vector<float> separate_residual;
  GemmParams g;
  g.m = p.m;
  g.n = p.n;
  g.k = p.k;
  g.a = in.a.data();
  g.lda = in.lda;
  g.packed_b = packed.data();
  g.bias = p.bias ? in.bias.data() : nullptr;
  g.c = c.data();
  g.ldc = in.ldc;
  g.act = p.act;
  if (p.residual == Residual::kSeparate) {
    // its own leading dimension, different from ldc (catches ldr/ldc mix-ups)
    const std::ptrdiff_t ldr = in.ldc + 5;
    separate_residual.assign(static_cast<std::size_t>(p.m) * ldr, 0.0f);
    for (int i = 0; i < p.m; ++i)
      for (int j = 0; j < p.n; ++j) separate_residual[i * ldr + j] = in.residual[i * in.ldc + j];
    g.residual = separate_residual.data();
    g.ldr = ldr;
  } else if (p.residual == Residual::kAliasC) {
    for (int i = 0; i < p.m; ++i)
      for (int j = 0; j < p.n; ++j) c[i * in.ldc + j] = in.residual[i * in.ldc + j];
    g.residual = c.data();
    g.ldr = in.ldc;
  }
  int max_rows = 0;
  for (const Tile& tl : tiles) max_rows = std::max(max_rows, tl.m1 - tl.m0);
  AlignedBuffer scratch(t.gemm_scratch_floats(max_rows, p.k));
  for (const Tile& tl : tiles) t.gemm(g, tl.m0, tl.m1, tl.n0, tl.n1, scratch.data());
  return c;
}

std::vector<float> run_whole(const KernelTable& t, const Inputs& in, bool pack_nn = false) {
  return run_gemm(t, in, {{0, in.prob.m, 0, in.prob.n}}, pack_nn);
}

// exact (double) result and per-element bound
void reference(const Inputs& in, std::vector<double>* want, std::vector<double>* bound) {
  const Problem& p = in.prob;
  want->assign(static_cast<std::size_t>(p.m) * in.ldc, 0.0);
  bound->assign(want->size(), 0.0);
  for (int i = 0; i < p.m; ++i) {
    for (int j = 0; j < p.n; ++j) {
      double s = 0.0, abs_sum = 0.0;
      for (int kk = 0; kk < p.k; ++kk) {
        const double prod = static_cast<double>(in.a[i * in.lda + kk]) *
                            in.w[static_cast<std::size_t>(j) * p.k + kk];
        s += prod;
        abs_sum += std::fabs(prod);
      }
      if (p.bias) {
        s += in.bias[j];
        abs_sum += std::fabs(in.bias[j]);
      }
      const double v = act_double(s, p.act);
      const double res = p.residual != Residual::kNone ? in.residual[i * in.ldc + j] : 0.0;
      const std::size_t idx = static_cast<std::size_t>(i) * in.ldc + j;
      (*want)[idx] = v + res;
      const double lip = p.act == Activation::kNone ? 1.0 : 1.13;
      (*bound)[idx] = lip * 2.0 * (p.k + 1) * kU * abs_sum + 4e-7 * std::fabs(s) +
                      (p.act == Activation::kNone ? 0.0 : 2e-6 * std::fabs(v)) +
                      2.0 * kU * (std::fabs(v) + std::fabs(res)) + 1e-30;
    }
  }
}

// Checks got against the exact result; `bound_scale` 2 when comparing two approximations.
void expect_close(const std::vector<float>& got, const Inputs& in, const std::vector<double>& want,
                  const std::vector<double>& bound, const char* what, double bound_scale = 1.0) {
  const Problem& p = in.prob;
  int failures = 0;
  for (int i = 0; i < p.m; ++i) {
    for (int j = 0; j < in.ldc; ++j) {
      const std::size_t idx = static_cast<std::size_t>(i) * in.ldc + j;
      if (j >= p.n) {
        if (p.residual != Residual::kAliasC) {
          ASSERT_EQ(got[idx], kSentinel)
              << what << ": wrote padding at (" << i << ", " << j << ") " << describe(p);
        }
        continue;
      }
      const double err = std::fabs(got[idx] - want[idx]);
      if (!(err <= bound_scale * bound[idx])) {
        ADD_FAILURE() << what << ": (" << i << ", " << j << ") got " << got[idx] << " want "
                      << want[idx] << " |err| " << err << " > bound " << bound_scale * bound[idx]
                      << "; " << describe(p);
        if (++failures > 5) return;
      }
    }
  }
}

class GemmTest : public ::testing::TestWithParam<Isa> {
 protected:
  void SetUp() override {
    if (!isa_supported(GetParam())) GTEST_SKIP() << to_string(GetParam()) << " not supported";
    seed_ = test::test_seed() + static_cast<std::uint64_t>(GetParam());
    rng_.seed(seed_);
    RecordProperty("seed", std::to_string(seed_));
    std::printf("[ seed     ] %llu (set ANOMNOVIC_TEST_SEED to replay)\n",
                static_cast<unsigned long long>(test::test_seed()));
  }
  const KernelTable& sut() const { return kernel_table(GetParam()); }
  const KernelTable& oracle() const { return kernel_table(Isa::kScalar); }

  std::uint64_t seed_ = 0;
  std::mt19937_64 rng_;
};

TEST_P(GemmTest, MatchesDoubleAndScalarReferenceAtTileEdges) {
  const int mr = sut().gemm_mr;
  const int nr = sut().gemm_nr;
  const std::vector<int> ms = {1, std::max(1, mr - 1), mr, mr + 1, 2 * mr, 3 * mr + 5};
  const std::vector<int> ns = {1, std::max(1, nr - 1), nr, nr + 1, 3 * nr + 5};
  // 255..257 and 511..513 straddle the K blocks of the AVX-512 and AVX2 kernels.
  const std::vector<int> ks = {1, 7, 255, 256, 257, 511, 512, 513, 768};
  for (int m : ms) {
    for (int n : ns) {
      for (int k : ks) {
        if (static_cast<long>(m) * n * k > 6'000'000) continue;  // keep the suite fast
        Problem p;
        p.m = m;
        p.n = n;
        p.k = k;
        p.bias = true;
        const Inputs in(p, rng_);
        std::vector<double> want, bound;
        reference(in, &want, &bound);
        const std::vector<float> got = run_whole(sut(), in);
        expect_close(got, in, want, bound, "vs double");
        const std::vector<float> ref = run_whole(oracle(), in);
        std::vector<double> ref_d(ref.begin(), ref.end());
        expect_close(got, in, ref_d, bound, "vs scalar ref", 2.0);
        if (HasFailure()) return;
      }
    }
  }
}

TEST_P(GemmTest, EveryEpilogue) {
  const int mr = sut().gemm_mr;
  const int nr = sut().gemm_nr;
  const std::vector<std::array<int, 3>> shapes = {{mr + 1, 3 * nr + 5, 7},
                                                  {2 * mr + 3, 2 * nr, 600}};
  for (const auto& s : shapes) {
    for (Activation act : {Activation::kNone, Activation::kGelu, Activation::kQuickGelu}) {
      for (bool bias : {false, true}) {
        for (Residual res : {Residual::kNone, Residual::kSeparate, Residual::kAliasC}) {
          for (int pad : {0, 3}) {
            Problem p;
            p.m = s[0];
            p.n = s[1];
            p.k = s[2];
            p.pad = pad;
            p.bias = bias;
            p.act = act;
            p.residual = res;
            const Inputs in(p, rng_);
            std::vector<double> want, bound;
            reference(in, &want, &bound);
            expect_close(run_whole(sut(), in), in, want, bound, "vs double");
            if (HasFailure()) return;
          }
        }
      }
    }
  }
}

// k = 1, b = 1: c = act(a) exactly, so this measures the activation alone over [-12, 12].
TEST_P(GemmTest, ActivationAccuracyOnExactInputs) {
  Problem p;
  p.m = 2401;
  p.n = 1;
  p.k = 1;
  for (Activation act : {Activation::kGelu, Activation::kQuickGelu}) {
    p.act = act;
    Inputs in(p, rng_);
    for (int i = 0; i < p.m; ++i) in.a[i] = -12.0f + 0.01f * static_cast<float>(i);
    in.w[0] = 1.0f;
    std::vector<double> want, bound;
    reference(in, &want, &bound);
    expect_close(run_whole(sut(), in), in, want, bound, "activation");
  }
}

TEST_P(GemmTest, PackNnEqualsPackNt) {
  const int nr = sut().gemm_nr;
  Problem p;
  p.m = 5;
  p.n = 2 * nr + 3;
  p.k = 37;
  p.bias = true;
  const Inputs in(p, rng_);
  const KernelTable& t = sut();
  std::vector<float> packed_nt(t.gemm_packed_floats(p.n, p.k), 1.0f);
  std::vector<float> packed_nn(packed_nt.size(), 2.0f);
  t.gemm_pack_nt(in.w.data(), p.n, p.k, p.k, packed_nt.data());
  const std::ptrdiff_t ldb = p.n + 5;
  std::vector<float> b(static_cast<std::size_t>(p.k) * ldb, 9.0f);
  for (int j = 0; j < p.n; ++j)
    for (int kk = 0; kk < p.k; ++kk) b[kk * ldb + j] = in.w[static_cast<std::size_t>(j) * p.k + kk];
  t.gemm_pack_nn(b.data(), p.k, p.n, ldb, packed_nn.data());
  EXPECT_EQ(packed_nt, packed_nn);
  const std::vector<float> c_nt = run_whole(t, in, false);
  const std::vector<float> c_nn = run_whole(t, in, true);
  EXPECT_EQ(0, std::memcmp(c_nt.data(), c_nn.data(), c_nt.size() * sizeof(float)));
  std::vector<double> want, bound;
  reference(in, &want, &bound);
  expect_close(c_nn, in, want, bound, "pack_nn vs double");
}

// Output bits must not depend on how the output is cut into tiles, nor on the tile order.
TEST_P(GemmTest, TiledIsBitIdenticalToWhole) {
  const int nr = sut().gemm_nr;
  for (Residual res : {Residual::kNone, Residual::kAliasC}) {
    Problem p;
    p.m = 61;
    p.n = 5 * nr + 7;
    p.k = 777;
    p.pad = 1;
    p.bias = true;
    p.act = Activation::kGelu;
    p.residual = res;
    const Inputs in(p, rng_);
    const std::vector<float> whole = run_whole(sut(), in);
    for (int trial = 0; trial < 4; ++trial) {
      // random row cuts; column cuts at random multiples of nr
      std::vector<int> mcuts = {0, p.m}, ncuts = {0, p.n};
      for (int c = 0; c < 4; ++c) mcuts.push_back(1 + static_cast<int>(rng_() % (p.m - 1)));
      for (int c = 0; c < 3; ++c) ncuts.push_back(nr * (1 + static_cast<int>(rng_() % (p.n / nr))));
      std::sort(mcuts.begin(), mcuts.end());
      std::sort(ncuts.begin(), ncuts.end());
      std::vector<Tile> tiles;
      for (std::size_t a = 0; a + 1 < mcuts.size(); ++a)
        for (std::size_t b = 0; b + 1 < ncuts.size(); ++b)
          if (mcuts[a] < mcuts[a + 1] && ncuts[b] < ncuts[b + 1])
            tiles.push_back({mcuts[a], mcuts[a + 1], ncuts[b], ncuts[b + 1]});
      if (trial % 2 == 1) std::reverse(tiles.begin(), tiles.end());
      const std::vector<float> tiled = run_gemm(sut(), in, tiles);
      ASSERT_EQ(0, std::memcmp(whole.data(), tiled.data(), whole.size() * sizeof(float)))
          << "tiling changed the result; trial " << trial << ", " << tiles.size() << " tiles, "
          << describe(p);
    }
  }
}

TEST(GemmTableTest, TileSizesAreMultiplesOfMicroTile) {
  for (Isa isa : kAllIsas) {
    if (!isa_supported(isa)) continue;
    const KernelTable& t = kernel_table(isa);
    EXPECT_EQ(t.gemm_tile_m % t.gemm_mr, 0) << to_string(isa);
    EXPECT_EQ(t.gemm_tile_n % t.gemm_nr, 0) << to_string(isa);
    EXPECT_GE(t.gemm_packed_floats(t.gemm_nr + 1, 3), static_cast<std::size_t>(t.gemm_nr + 1) * 3);
  }
}

INSTANTIATE_TEST_SUITE_P(AllIsas, GemmTest, ::testing::ValuesIn(kAllIsas),
                         [](const ::testing::TestParamInfo<Isa>& info) {
                           return std::string(to_string(info.param));
                         });

}  // namespace
}  // namespace anomnovic::kernels
