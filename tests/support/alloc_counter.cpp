// alloc_counter.cpp: interposes malloc & co. for the whole process.
#include "alloc_counter.hpp"

#include <malloc.h>

#include <atomic>
#include <cstddef>

extern "C" {
void* __libc_malloc(std::size_t);
void* __libc_calloc(std::size_t, std::size_t);
void* __libc_realloc(void*, std::size_t);
void* __libc_memalign(std::size_t, std::size_t);
void __libc_free(void*);
}

namespace {
std::atomic<bool> g_on{false};
std::atomic<std::uint64_t> g_allocs{0};
std::atomic<std::uint64_t> g_frees{0};
// Static TLS of the executable (initial-exec): reading it never allocates.
__attribute__((tls_model("initial-exec"))) thread_local std::uint64_t t_allocs = 0;
inline void count_alloc() noexcept {
  ++t_allocs;
  if (g_on.load(std::memory_order_relaxed)) g_allocs.fetch_add(1, std::memory_order_relaxed);
}
}  // namespace

namespace anomnovic::testing {
std::uint64_t heap_allocations() noexcept { return g_allocs.load(); }
std::uint64_t heap_frees() noexcept { return g_frees.load(); }
void set_heap_counting(bool on) noexcept { g_on.store(on); }
std::uint64_t thread_heap_allocations() noexcept { return t_allocs; }
}  // namespace anomnovic::testing

#if defined(__SANITIZE_ADDRESS__)
// Under AddressSanitizer the allocator belongs to ASan: count through its hooks instead of
// interposing malloc (which ASan already does).
extern "C" int __sanitizer_install_malloc_and_free_hooks(void (*malloc_hook)(const volatile void*,
                                                                             std::size_t),
                                                         void (*free_hook)(const volatile void*));
namespace {
void on_malloc(const volatile void*, std::size_t) { count_alloc(); }
void on_free(const volatile void* p) {
  if (p != nullptr && g_on.load(std::memory_order_relaxed)) g_frees.fetch_add(1);
}
[[maybe_unused]] const int g_hooks = __sanitizer_install_malloc_and_free_hooks(on_malloc, on_free);
}  // namespace
#else
extern "C" {
void* malloc(std::size_t n) {
  count_alloc();
  return __libc_malloc(n);
}
void* calloc(std::size_t a, std::size_t b) {
  count_alloc();
  return __libc_calloc(a, b);
}
void* realloc(void* p, std::size_t n) {
  count_alloc();
  return __libc_realloc(p, n);
}
void free(void* p) {
  if (p != nullptr && g_on.load(std::memory_order_relaxed)) g_frees.fetch_add(1);
  __libc_free(p);
}
void* memalign(std::size_t a, std::size_t n) {
  count_alloc();
  return __libc_memalign(a, n);
}
void* aligned_alloc(std::size_t a, std::size_t n) {
  count_alloc();
  return __libc_memalign(a, n);
}
int posix_memalign(void** out, std::size_t a, std::size_t n) {
  count_alloc();
  void* p = __libc_memalign(a, n);
  if (p == nullptr) return 12;  // ENOMEM
  *out = p;
  return 0;
}
}
#endif
