// GEMM with A packed once (gemm_pack_a) must give exactly the bits of the GEMM that packs A
// itself, for any split of the packing into block ranges and of the output into tiles.
#include <gtest/gtest.h>

#include <cstring>
#include <random>
#include <vector>

#include "anomnovic/kernels/kernels.hpp"
#include "kernel_tester.hpp"

namespace anomnovic::kernels {
namespace {

using test::AlignedBuffer;

class GemmPackedATest : public ::testing::TestWithParam<Isa> {};

TEST_P(GemmPackedATest, PrepackedAIsBitIdenticalToPerCallPacking) {
  if (!isa_supported(GetParam())) GTEST_SKIP() << "CPU lacks this ISA";
  const KernelTable& t = kernel_table(GetParam());
  const std::uint64_t seed = test::test_seed();
  SCOPED_TRACE("seed " + std::to_string(seed));
  std::mt19937_64 rng(seed);
  const int mr = t.gemm_mr, nr = t.gemm_nr;
  for (int m : {1, mr - 1 > 0 ? mr - 1 : 1, mr, mr + 1, 3 * mr + 5, 197}) {
    for (int k : {1, 7, 300, 769}) {  // 300 and 769 cross the K-block sizes (256 / 512)
      const int n = 3 * nr + 5;
      std::vector<float> a(static_cast<std::size_t>(m) * (k + 3)),
          w(static_cast<std::size_t>(n) * k), bias(n), res(static_cast<std::size_t>(m) * n);
      test::fill_uniform(a, rng);
      test::fill_uniform(w, rng);
      test::fill_uniform(bias, rng);
      test::fill_uniform(res, rng);
      AlignedBuffer packed_b(t.gemm_packed_floats(n, k));
      t.gemm_pack_nt(w.data(), n, k, k, packed_b.data());
      GemmParams p;
      p.m = m;
      p.n = n;
      p.k = k;
      p.a = a.data();
      p.lda = k + 3;
      p.packed_b = packed_b.data();
      p.bias = bias.data();
      p.residual = res.data();
      p.ldr = n;
      p.act = Activation::kGelu;
      p.ldc = n;
      AlignedBuffer scratch(t.gemm_scratch_floats(m, k) + 16);
      std::vector<float> want(static_cast<std::size_t>(m) * n), got(want.size(), -1.0f);
      p.c = want.data();
      t.gemm(p, 0, m, 0, n, scratch.data());

      // Pack A in two uneven block ranges, as two workers would.
      AlignedBuffer packed_a(t.gemm_packed_a_floats(m, k));
      std::memset(packed_a.data(), 0xff, packed_a.size() * sizeof(float));  // NaN garbage
      const int blocks = (m + mr - 1) / mr;
      const int split = blocks / 3;
      t.gemm_pack_a(a.data(), p.lda, m, k, 0, split, packed_a.data());
      t.gemm_pack_a(a.data(), p.lda, m, k, split, blocks, packed_a.data());
      p.packed_a = packed_a.data();
      p.a = nullptr;  // must not be read
      p.c = got.data();
      // Tiles: row bounds at multiples of mr, column bounds at multiples of nr.
      const int row_split = std::min(m, mr * ((blocks + 1) / 2));
      for (int r0 : {0, row_split}) {
        const int r1 = r0 == 0 ? row_split : m;
        for (int c0 = 0; c0 < n; c0 += 2 * nr)
          t.gemm(p, r0, r1, c0, std::min(n, c0 + 2 * nr), scratch.data());
      }
      ASSERT_EQ(std::memcmp(got.data(), want.data(), want.size() * sizeof(float)), 0)
          << "m " << m << " k " << k;
    }
  }
}

INSTANTIATE_TEST_SUITE_P(AllIsas, GemmPackedATest,
                         ::testing::Values(Isa::kScalar, Isa::kAvx2, Isa::kAvx512),
                         [](const auto& param_info) {
                           return std::string(to_string(param_info.param));
                         });

}  // namespace
}  // namespace anomnovic::kernels
