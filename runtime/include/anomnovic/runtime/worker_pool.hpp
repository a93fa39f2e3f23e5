// worker_pool.hpp: a fixed set of worker threads, optionally pinned to a CPU list, that run
// the tiles of one graph node at a time.
//
//   auto pool = WorkerPool::create({.threads = 2, .cpus = {0, 1}});
//   pool->run(&my_tile_fn, &ctx, n_tiles, Placement::kDynamic);   // returns when all are done
//
// The calling thread is worker 0 and works too; workers 1..N-1 are threads owned by the pool.
// Placement:
//   kStatic  - tile i runs on worker i mod N (repeatable timing on isolated cores);
//   kDynamic - workers claim tiles from an atomic counter (robust when another process
//              takes a core: a descheduled worker does not hold the others up).
// Between runs workers spin for `spin_iterations` pause loops, then sleep on a futex; the
// caller waits for stragglers the same way. run() does not allocate, lock or throw.
// One run() at a time: the pool is driven by one thread (the pipeline thread).
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

enum class Placement : int { kStatic = 0, kDynamic = 1 };
const char* to_string(Placement p) noexcept;
bool parse_placement(const std::string& text, Placement* out) noexcept;

struct WorkerPoolConfig {
  int threads = 1;              // workers including the caller, >= 1
  std::vector<int> cpus;        // empty: no pinning; else one CPU per worker (cpus[0]: the caller)
  bool pin_caller = false;      // with cpus: also pin the calling thread to cpus[0] at create()
  int spin_iterations = 20000;  // pause-loop iterations before sleeping on the futex
};

// Parses "0,1" or "0-3,6" into a CPU list; false on anything else.
bool parse_cpu_list(const std::string& text, std::vector<int>* out) noexcept;

class WorkerPool {
 public:
  using TileFn = void (*)(void* ctx, int tile, int worker) noexcept;

  static Expected<std::unique_ptr<WorkerPool>> create(const WorkerPoolConfig& config);
  ~WorkerPool();
  WorkerPool(const WorkerPool&) = delete;
  WorkerPool& operator=(const WorkerPool&) = delete;

  int size() const noexcept { return n_workers_; }
  const WorkerPoolConfig& config() const noexcept { return config_; }

  // Runs fn(ctx, tile, worker) for every tile in [0, n_tiles) and returns when all finished.
  void run(TileFn fn, void* ctx, int n_tiles, Placement placement) noexcept;

 private:
  explicit WorkerPool(const WorkerPoolConfig& config);
  void worker_main(int worker) noexcept;
  void work(int worker) noexcept;

  WorkerPoolConfig config_;
  int n_workers_ = 1;
  std::vector<std::thread> threads_;

  // The current job (written by the caller before generation_ is bumped).
  TileFn fn_ = nullptr;
  void* ctx_ = nullptr;
  int n_tiles_ = 0;
  Placement placement_ = Placement::kDynamic;
  bool stop_ = false;

  alignas(64) std::atomic<std::uint32_t> generation_{0};
  alignas(64) std::atomic<int> next_tile_{0};
  alignas(64) std::atomic<std::uint32_t> remaining_{0};
  alignas(64) std::atomic<int> sleeping_workers_{0};
  std::atomic<int> caller_sleeping_{0};
};

// Pins the calling thread to one CPU. Returns false if not permitted.
bool pin_current_thread(int cpu) noexcept;

}  // namespace anomnovic::runtime
