// alloc_counter.hpp: counts heap calls (malloc, calloc, realloc, aligned allocations, and so
// every operator new) made by any thread of the process while counting is enabled.
//
//   anomnovic::testing::AllocCounter counter;     // starts counting
//   model->run(1);
//   EXPECT_EQ(counter.allocations(), 0u);
//
// Link anomnovic_alloc_counter into the test executable: it interposes the libc allocator
// entry points and forwards to glibc's __libc_* implementations.
#pragma once

#include <cstdint>

namespace anomnovic::testing {

std::uint64_t heap_allocations() noexcept;  // total since process start (while enabled)
std::uint64_t heap_frees() noexcept;
void set_heap_counting(bool on) noexcept;
// Heap calls made so far by the calling thread (always counted, whatever set_heap_counting says):
// read it on one thread twice to see what that thread alone allocated in between.
std::uint64_t thread_heap_allocations() noexcept;

class AllocCounter {
 public:
  AllocCounter() noexcept : alloc0_(heap_allocations()), free0_(heap_frees()) {
    set_heap_counting(true);
  }
  ~AllocCounter() { set_heap_counting(false); }
  std::uint64_t allocations() const noexcept { return heap_allocations() - alloc0_; }
  std::uint64_t frees() const noexcept { return heap_frees() - free0_; }

 private:
  std::uint64_t alloc0_;
  std::uint64_t free0_;
};

}  // namespace anomnovic::testing
