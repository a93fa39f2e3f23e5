// arena.hpp: one block of memory, sized at plan time, carved into 64-byte aligned buffers.
//
//   ArenaPlan plan;
//   const std::size_t x_off = plan.add<float>(tokens * width);   // build time
//   Arena arena;  if (auto r = arena.reserve(plan); !r) return r.error();
//   float* x = arena.at<float>(x_off);
//
// The arena never grows: everything a graph touches per frame is planned up front, so the
// frame path only reuses this block. AlignedBuffer is the same idea for one owned buffer
// (packed weights).
#pragma once

#include <cstddef>
#include <cstdint>
#include <utility>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

inline constexpr std::size_t kArenaAlignment = 64;
// Kernels may read up to this many bytes past the end of a buffer (SIMD tails).
inline constexpr std::size_t kArenaPadding = 64;

class ArenaPlan {
 public:
  // Reserves `bytes` (rounded up, padded) and returns its offset from the arena base.
  std::size_t add_bytes(std::size_t bytes) noexcept;
  template <class T>
  std::size_t add(std::size_t count) noexcept {
    return add_bytes(count * sizeof(T));
  }
  std::size_t total_bytes() const noexcept { return total_; }

 private:
  std::size_t total_ = 0;
};

// An owned, 64-byte aligned, zero-initialised block. Move-only.
class AlignedBuffer {
 public:
  AlignedBuffer() = default;
  ~AlignedBuffer();
  AlignedBuffer(AlignedBuffer&& other) noexcept
      : data_(std::exchange(other.data_, nullptr)), bytes_(std::exchange(other.bytes_, 0)) {}
  AlignedBuffer& operator=(AlignedBuffer&& other) noexcept;
  AlignedBuffer(const AlignedBuffer&) = delete;
  AlignedBuffer& operator=(const AlignedBuffer&) = delete;

  // Allocates (and touches every page, so the frame path never faults them in).
  Result allocate(std::size_t bytes);
  std::byte* data() noexcept { return data_; }
  const std::byte* data() const noexcept { return data_; }
  std::size_t size_bytes() const noexcept { return bytes_; }
  template <class T>
  T* as() noexcept {
    return reinterpret_cast<T*>(data_);
  }

 private:
  std::byte* data_ = nullptr;
  std::size_t bytes_ = 0;
};

class Arena {
 public:
  // One allocation of plan.total_bytes(); fails (kArenaTooSmall) past `limit_bytes` if given.
  Result reserve(const ArenaPlan& plan, std::size_t limit_bytes = 0);
  template <class T>
  T* at(std::size_t offset) noexcept {
    return reinterpret_cast<T*>(block_.data() + offset);
  }
  std::size_t bytes_capacity() const noexcept { return block_.size_bytes(); }

 private:
  AlignedBuffer block_;
};

}  // namespace anomnovic::runtime
