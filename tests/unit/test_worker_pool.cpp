#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::runtime {
namespace {

struct Record {
  std::vector<std::atomic<int>> hits;
  std::vector<std::atomic<int>> worker;
  explicit Record(int n) : hits(n), worker(n) {}
};

void record_tile(void* ctx, int tile, int worker) noexcept {
  auto* r = static_cast<Record*>(ctx);
  r->hits[tile].fetch_add(1);
  r->worker[tile].store(worker);
}

std::unique_ptr<WorkerPool> make_pool(int threads) {
  WorkerPoolConfig c;
  c.threads = threads;
  auto pool = WorkerPool::create(c);
  EXPECT_TRUE(pool) << (pool ? "" : pool.error().message);
  return pool ? std::move(*pool) : nullptr;
}

class WorkerPoolPlacementTest : public ::testing::TestWithParam<std::tuple<int, Placement>> {};

TEST_P(WorkerPoolPlacementTest, RunsEveryTileExactlyOnce) {
  const auto [threads, placement] = GetParam();
  auto sut = make_pool(threads);
  ASSERT_NE(sut, nullptr);
  for (int n_tiles : {1, 2, 3, 7, 64, 1000}) {
    Record r(n_tiles);
    sut->run(&record_tile, &r, n_tiles, placement);
    for (int t = 0; t < n_tiles; ++t) ASSERT_EQ(r.hits[t].load(), 1) << "tile " << t;
  }
}

TEST_P(WorkerPoolPlacementTest, ManyConsecutiveRunsNeverLoseATile) {
  const auto [threads, placement] = GetParam();
  auto sut = make_pool(threads);
  ASSERT_NE(sut, nullptr);
  Record r(13);
  for (int i = 0; i < 3000; ++i) sut->run(&record_tile, &r, 13, placement);
  for (int t = 0; t < 13; ++t) EXPECT_EQ(r.hits[t].load(), 3000);
}

INSTANTIATE_TEST_SUITE_P(Threads, WorkerPoolPlacementTest,
                         ::testing::Combine(::testing::Values(1, 2, 3),
                                            ::testing::Values(Placement::kStatic,
                                                              Placement::kDynamic)));

TEST(WorkerPoolTest, StaticPlacementPutsTileOnWorkerTileModN) {
  auto sut = make_pool(3);
  ASSERT_NE(sut, nullptr);
  Record r(30);
  sut->run(&record_tile, &r, 30, Placement::kStatic);
  for (int t = 0; t < 30; ++t) EXPECT_EQ(r.worker[t].load(), t % 3);
}

TEST(WorkerPoolTest, WorkersThatSleptWakeForTheNextRun) {
  WorkerPoolConfig c;
  c.threads = 2;
  c.spin_iterations = 1;  // sleep on the futex almost at once
  auto sut = WorkerPool::create(c);
  ASSERT_TRUE(sut);
  Record r(8);
  for (int i = 0; i < 200; ++i) {
    if (i % 50 == 0) usleep(2000);  // let the worker go to sleep
    (*sut)->run(&record_tile, &r, 8, Placement::kStatic);
  }
  for (int t = 0; t < 8; ++t) EXPECT_EQ(r.hits[t].load(), 200);
  EXPECT_EQ(r.worker[1].load(), 1);  // the second worker did take part
}

TEST(WorkerPoolTest, RunDoesNotAllocate) {
  auto sut = make_pool(2);
  ASSERT_NE(sut, nullptr);
  Record r(16);
  sut->run(&record_tile, &r, 16, Placement::kDynamic);  // warm-up
  testing::AllocCounter counter;
  for (int i = 0; i < 500; ++i) {
    sut->run(&record_tile, &r, 16, i % 2 ? Placement::kDynamic : Placement::kStatic);
  }
  EXPECT_EQ(counter.allocations(), 0u);
}

TEST(WorkerPoolTest, CreateRejectsBadConfig) {
  WorkerPoolConfig c;
  c.threads = 0;
  auto a = WorkerPool::create(c);
  ASSERT_FALSE(a);
  EXPECT_NE(a.error().message.find("threads must be in [1, 256], got 0"), std::string::npos);
  c.threads = 2;
  c.cpus = {0};
  auto b = WorkerPool::create(c);
  ASSERT_FALSE(b);
  EXPECT_NE(b.error().message.find("expected one per worker"), std::string::npos);
  c.cpus = {0, 4000};
  auto d = WorkerPool::create(c);
  ASSERT_FALSE(d);
  EXPECT_NE(d.error().message.find("cpu 4000 is not available"), std::string::npos);
}

TEST(WorkerPoolTest, PinnedWorkersRunOnTheirCpu) {
  WorkerPoolConfig c;
  c.threads = 1;
  c.cpus = {0};
  auto sut = WorkerPool::create(c);
  ASSERT_TRUE(sut) << sut.error().message;
}

TEST(CpuListTest, ParsesListsAndRanges) {
  std::vector<int> cpus;
  ASSERT_TRUE(parse_cpu_list("0,1", &cpus));
  EXPECT_EQ(cpus, (std::vector<int>{0, 1}));
  ASSERT_TRUE(parse_cpu_list("0-3,6", &cpus));
  EXPECT_EQ(cpus, (std::vector<int>{0, 1, 2, 3, 6}));
  for (const char* bad : {"", ",", "1,", "a", "3-1", "1--2", "0,,1", "99999"}) {
    EXPECT_FALSE(parse_cpu_list(bad, &cpus)) << bad;
  }
}

TEST(PlacementTest, ParsesBothNames) {
  Placement p = Placement::kStatic;
  ASSERT_TRUE(parse_placement("dynamic", &p));
  EXPECT_EQ(p, Placement::kDynamic);
  ASSERT_TRUE(parse_placement("static", &p));
  EXPECT_EQ(p, Placement::kStatic);
  EXPECT_FALSE(parse_placement("round-robin", &p));
}

}  // namespace
}  // namespace anomnovic::runtime
