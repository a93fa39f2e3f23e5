#include <gtest/gtest.h>
#include <stdlib.h>

#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/kernels/kernels.hpp"

namespace anomnovic::kernels {
namespace {

TEST(CpuFeaturesTest, ParseIsaRoundTripsEveryName) {
  for (Isa isa : kAllIsas) {
    Isa parsed = Isa::kScalar;
    ASSERT_TRUE(parse_isa(to_string(isa), &parsed));
    EXPECT_EQ(parsed, isa);
  }
  Isa out = Isa::kScalar;
  EXPECT_FALSE(parse_isa("sse9", &out));
}

TEST(CpuFeaturesTest, BestIsaIsSupportedAndScalarAlwaysIs) {
  EXPECT_TRUE(isa_supported(Isa::kScalar));
  EXPECT_TRUE(isa_supported(best_isa()));
}

TEST(CpuFeaturesTest, ResolveIsaPrefersFlagThenEnvironmentThenBest) {
  unsetenv("ANOMNOVIC_ISA");
  Isa isa = Isa::kAvx2;
  const char* err = nullptr;
  ASSERT_TRUE(resolve_isa("", &isa, &err));
  EXPECT_EQ(isa, best_isa());
  setenv("ANOMNOVIC_ISA", "scalar", 1);
  ASSERT_TRUE(resolve_isa("", &isa, &err));
  EXPECT_EQ(isa, Isa::kScalar);
  if (isa_supported(Isa::kAvx2)) {
    ASSERT_TRUE(resolve_isa("avx2", &isa, &err));  // the flag wins over the environment
    EXPECT_EQ(isa, Isa::kAvx2);
  }
  setenv("ANOMNOVIC_ISA", "bogus", 1);
  EXPECT_FALSE(resolve_isa("", &isa, &err));
  ASSERT_NE(err, nullptr);
  EXPECT_NE(std::string(err).find("unknown ISA"), std::string::npos);
  unsetenv("ANOMNOVIC_ISA");
}

TEST(CpuFeaturesTest, EveryTableReportsItsIsaAndUsableTileSizes) {
  for (Isa isa : kAllIsas) {
    if (!isa_supported(isa)) continue;
    const KernelTable& t = kernel_table(isa);
    EXPECT_EQ(t.isa, isa);
    EXPECT_GT(t.gemm_mr, 0);
    EXPECT_GT(t.gemm_nr, 0);
    EXPECT_EQ(t.gemm_tile_n % t.gemm_nr, 0) << to_string(isa);
    EXPECT_NE(t.gemm, nullptr);
    EXPECT_NE(t.attention, nullptr);
  }
}

}  // namespace
}  // namespace anomnovic::kernels
