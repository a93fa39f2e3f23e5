#include <gtest/gtest.h>

#include <cstdint>

#include "anomnovic/runtime/arena.hpp"
#include "anomnovic/runtime/tensor.hpp"

namespace anomnovic::runtime {
namespace {

TEST(ArenaPlanTest, OffsetsAreAlignedAndDoNotOverlap) {
  ArenaPlan plan;
  const std::size_t a = plan.add<float>(3);
  const std::size_t b = plan.add<float>(100);
  const std::size_t c = plan.add_bytes(1);
  EXPECT_EQ(a % kArenaAlignment, 0u);
  EXPECT_EQ(b % kArenaAlignment, 0u);
  EXPECT_EQ(c % kArenaAlignment, 0u);
  EXPECT_GE(b, a + 3 * sizeof(float) + kArenaPadding);
  EXPECT_GE(c, b + 100 * sizeof(float) + kArenaPadding);
  EXPECT_GE(plan.total_bytes(), c + 1 + kArenaPadding);
}

TEST(ArenaTest, ReserveGivesAlignedZeroedBlockOfPlannedSize) {
  ArenaPlan plan;
  const std::size_t off = plan.add<float>(1000);
  Arena sut;
  ASSERT_TRUE(sut.reserve(plan));
  EXPECT_EQ(sut.bytes_capacity(), plan.total_bytes());
  float* p = sut.at<float>(off);
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(p) % kArenaAlignment, 0u);
  for (int i = 0; i < 1000; ++i) ASSERT_EQ(p[i], 0.0f);
}

TEST(ArenaTest, ReserveFailsWhenPlanExceedsLimit) {
  ArenaPlan plan;
  plan.add<float>(1 << 20);
  Arena sut;
  const Result r = sut.reserve(plan, 1024);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kArenaTooSmall);
  EXPECT_NE(r.error().message.find("limit is 1024"), std::string::npos);
}

TEST(AlignedBufferTest, MoveTransfersOwnership) {
  AlignedBuffer a;
  ASSERT_TRUE(a.allocate(256));
  std::byte* p = a.data();
  AlignedBuffer b = std::move(a);
  EXPECT_EQ(b.data(), p);
  EXPECT_EQ(a.data(), nullptr);
  EXPECT_EQ(b.size_bytes(), 256u);
}

TEST(TensorViewTest, ContiguousViewHasRowMajorStridesAndIndexesItems) {
  float buf[2 * 3 * 4] = {};
  for (int i = 0; i < 24; ++i) buf[i] = static_cast<float>(i);
  const TensorView sut = TensorView::contiguous(buf, {2, 3, 4});
  EXPECT_EQ(sut.numel(), 24);
  EXPECT_EQ(sut.strides[0], 12);
  EXPECT_EQ(sut.strides[2], 1);
  EXPECT_TRUE(sut.is_contiguous());
  const TensorView item = sut[1];
  EXPECT_EQ(item.rank, 2);
  EXPECT_EQ(item.shape[0], 3);
  EXPECT_EQ(item.data[0], 12.0f);
  EXPECT_EQ(item[2].data[3], 23.0f);
}

TEST(TensorViewTest, TransposedStridesAreNotContiguous) {
  float buf[6] = {};
  TensorView sut = TensorView::contiguous(buf, {2, 3});
  std::swap(sut.shape[0], sut.shape[1]);
  std::swap(sut.strides[0], sut.strides[1]);
  EXPECT_FALSE(sut.is_contiguous());
}

}  // namespace
}  // namespace anomnovic::runtime
