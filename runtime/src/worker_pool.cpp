// worker_pool.cpp: generation-counter job hand-off, spin-then-futex waits.
//
// Missed wake-ups are impossible because every flag below is seq_cst: a sleeper first
// announces itself (sleeping_ += 1), then re-checks the word in FUTEX_WAIT (which returns
// at once if it changed); a waker first changes the word, then reads the sleeper count.
#include "anomnovic/runtime/worker_pool.hpp"

#include <linux/futex.h>
#include <pthread.h>
#include <sched.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <string>

#if defined(__x86_64__)
#include <immintrin.h>
#define ANOMNOVIC_PAUSE() _mm_pause()
#else
#define ANOMNOVIC_PAUSE() ((void)0)
#endif

namespace anomnovic::runtime {
namespace {

static_assert(sizeof(std::atomic<std::uint32_t>) == sizeof(std::uint32_t));

void futex_wait(std::atomic<std::uint32_t>* word, std::uint32_t expected) noexcept {
  syscall(SYS_futex, reinterpret_cast<std::uint32_t*>(word), FUTEX_WAIT_PRIVATE, expected, nullptr,
          nullptr, 0);
}

void futex_wake_all(std::atomic<std::uint32_t>* word) noexcept {
  syscall(SYS_futex, reinterpret_cast<std::uint32_t*>(word), FUTEX_WAKE_PRIVATE, INT32_MAX, nullptr,
          nullptr, 0);
}

}  // namespace

const char* to_string(Placement p) noexcept {
  return p == Placement::kStatic ? "static" : "dynamic";
}

bool parse_placement(const std::string& text, Placement* out) noexcept {
  if (text == "static") {
    *out = Placement::kStatic;
    return true;
  }
  if (text == "dynamic") {
    *out = Placement::kDynamic;
    return true;
  }
  return false;
}

bool parse_cpu_list(const std::string& text, std::vector<int>* out) noexcept {
  std::vector<int> cpus;
  std::size_t i = 0;
  auto read_int = [&](int* v) {
    if (i >= text.size() || text[i] < '0' || text[i] > '9') return false;
    long x = 0;
    while (i < text.size() && text[i] >= '0' && text[i] <= '9') {
      x = x * 10 + (text[i] - '0');
      if (x > 4095) return false;
      ++i;
    }
    *v = static_cast<int>(x);
    return true;
  };
  while (i < text.size()) {
    int a = 0;
    if (!read_int(&a)) return false;
    int b = a;
    if (i < text.size() && text[i] == '-') {
      ++i;
      if (!read_int(&b) || b < a) return false;
    }
    for (int c = a; c <= b; ++c) cpus.push_back(c);
    if (i < text.size()) {
      if (text[i] != ',') return false;
      ++i;
      if (i == text.size()) return false;
    }
  }
  if (cpus.empty()) return false;
  *out = std::move(cpus);
  return true;
}

bool pin_current_thread(int cpu) noexcept {
  cpu_set_t set;
  CPU_ZERO(&set);
  CPU_SET(cpu, &set);
  return pthread_setaffinity_np(pthread_self(), sizeof(set), &set) == 0;
}

WorkerPool::WorkerPool(const WorkerPoolConfig& config)
    : config_(config), n_workers_(config.threads) {}

Expected<std::unique_ptr<WorkerPool>> WorkerPool::create(const WorkerPoolConfig& config) {
  if (config.threads < 1 || config.threads > 256) {
    return make_error(Status::kInvalidArgument, "worker pool: threads must be in [1, 256], got " +
                                                    std::to_string(config.threads));
  }
  if (!config.cpus.empty() && static_cast<int>(config.cpus.size()) != config.threads) {
    return make_error(Status::kInvalidArgument, "worker pool: cpu list has " +
                                                    std::to_string(config.cpus.size()) +
                                                    " entries, expected one per worker (" +
                                                    std::to_string(config.threads) + ")");
  }
  if (!config.cpus.empty()) {
    cpu_set_t allowed;
    CPU_ZERO(&allowed);
    if (sched_getaffinity(0, sizeof(allowed), &allowed) == 0) {
      for (int cpu : config.cpus) {
        if (cpu < 0 || cpu >= CPU_SETSIZE || !CPU_ISSET(cpu, &allowed)) {
          return make_error(Status::kInvalidArgument, "worker pool: cpu " + std::to_string(cpu) +
                                                          " is not available to this process");
        }
      }
    }
  }
  std::unique_ptr<WorkerPool> pool(new WorkerPool(config));
  if (!config.cpus.empty() && config.pin_caller && !pin_current_thread(config.cpus[0])) {
    return make_error(Status::kUnsupported, "worker pool: cannot pin the calling thread to cpu " +
                                                std::to_string(config.cpus[0]));
  }
  pool->threads_.reserve(static_cast<std::size_t>(config.threads - 1));
  for (int w = 1; w < config.threads; ++w) {
    pool->threads_.emplace_back([p = pool.get(), w] { p->worker_main(w); });
    if (!config.cpus.empty()) {
      cpu_set_t set;
      CPU_ZERO(&set);
      CPU_SET(config.cpus[static_cast<std::size_t>(w)], &set);
      const int rc =
          pthread_setaffinity_np(pool->threads_.back().native_handle(), sizeof(set), &set);
      if (rc != 0) {
        return make_error(Status::kUnsupported,
                          "worker pool: cannot pin worker " + std::to_string(w) + " to cpu " +
                              std::to_string(config.cpus[static_cast<std::size_t>(w)]) + ": " +
                              std::strerror(rc));
      }
    }
  }
  return pool;
}

WorkerPool::~WorkerPool() {
  stop_ = true;
  generation_.fetch_add(1);
  futex_wake_all(&generation_);
  for (std::thread& t : threads_) t.join();
}

void WorkerPool::work(int worker) noexcept {
  if (placement_ == Placement::kStatic) {
    for (int t = worker; t < n_tiles_; t += n_workers_) fn_(ctx_, t, worker);
  } else {
    for (int t = next_tile_.fetch_add(1, std::memory_order_relaxed); t < n_tiles_;
         t = next_tile_.fetch_add(1, std::memory_order_relaxed)) {
      fn_(ctx_, t, worker);
    }
  }
}

void WorkerPool::worker_main(int worker) noexcept {
  // The generation every worker starts from is the pool's initial one (0), not whatever it
  // is when this thread first gets to run: a job may already have been posted by then.
  std::uint32_t seen = 0;
  for (;;) {
    std::uint32_t now = generation_.load();
    for (int i = 0; now == seen && i < config_.spin_iterations; ++i) {
      ANOMNOVIC_PAUSE();
      now = generation_.load(std::memory_order_acquire);
    }
    while (now == seen) {
      sleeping_workers_.fetch_add(1);
      futex_wait(&generation_, seen);
      sleeping_workers_.fetch_sub(1);
      now = generation_.load();
    }
    seen = now;
    if (stop_) return;
    work(worker);
    if (remaining_.fetch_sub(1) == 1 && caller_sleeping_.load() != 0) {
      futex_wake_all(&remaining_);
    }
  }
}

void WorkerPool::run(TileFn fn, void* ctx, int n_tiles, Placement placement) noexcept {
  if (n_tiles <= 0) return;
  if (n_workers_ == 1 || n_tiles == 1) {
    for (int t = 0; t < n_tiles; ++t) fn(ctx, t, 0);
    return;
  }
  fn_ = fn;
  ctx_ = ctx;
  n_tiles_ = n_tiles;
  placement_ = placement;
  next_tile_.store(0, std::memory_order_relaxed);
  remaining_.store(static_cast<std::uint32_t>(n_workers_ - 1));
  generation_.fetch_add(1);  // seq_cst: publishes the job fields above
  if (sleeping_workers_.load() != 0) futex_wake_all(&generation_);

  work(0);

  std::uint32_t left = remaining_.load();
  for (int i = 0; left != 0 && i < config_.spin_iterations; ++i) {
    ANOMNOVIC_PAUSE();
    left = remaining_.load(std::memory_order_acquire);
  }
  while (left != 0) {
    caller_sleeping_.store(1);
    left = remaining_.load();
    if (left != 0) futex_wait(&remaining_, left);
    caller_sleeping_.store(0);
    left = remaining_.load();
  }
}

}  // namespace anomnovic::runtime
