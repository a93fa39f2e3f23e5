#include "anomnovic/runtime/arena.hpp"

#include <cstdlib>
#include <cstring>
#include <string>

namespace anomnovic::runtime {

std::size_t ArenaPlan::add_bytes(std::size_t bytes) noexcept {
  const std::size_t offset = total_;
  const std::size_t padded = bytes + kArenaPadding;
  total_ += (padded + kArenaAlignment - 1) / kArenaAlignment * kArenaAlignment;
  return offset;
}

AlignedBuffer::~AlignedBuffer() { std::free(data_); }

AlignedBuffer& AlignedBuffer::operator=(AlignedBuffer&& other) noexcept {
  if (this != &other) {
    std::free(data_);
    data_ = std::exchange(other.data_, nullptr);
    bytes_ = std::exchange(other.bytes_, 0);
  }
  return *this;
}

Result AlignedBuffer::allocate(std::size_t bytes) {
  std::free(data_);
  data_ = nullptr;
  bytes_ = 0;
  const std::size_t rounded =
      (bytes + kArenaPadding + kArenaAlignment - 1) / kArenaAlignment * kArenaAlignment;
  void* p = std::aligned_alloc(kArenaAlignment, rounded);
  if (p == nullptr) {
    return make_error(Status::kArenaTooSmall,
                      "cannot allocate " + std::to_string(rounded) + " bytes");
  }
  std::memset(p, 0, rounded);  // touches every page now, not on the frame path
  data_ = static_cast<std::byte*>(p);
  bytes_ = bytes;
  return {};
}

Result Arena::reserve(const ArenaPlan& plan, std::size_t limit_bytes) {
  if (limit_bytes != 0 && plan.total_bytes() > limit_bytes) {
    return make_error(Status::kArenaTooSmall, "arena needs " + std::to_string(plan.total_bytes()) +
                                                  " bytes, limit is " +
                                                  std::to_string(limit_bytes));
  }
  return block_.allocate(plan.total_bytes());
}

}  // namespace anomnovic::runtime
