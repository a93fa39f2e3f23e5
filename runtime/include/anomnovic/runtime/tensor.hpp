// tensor.hpp: non-owning views of f32 tensors in an arena (or any caller's buffer).
//
// A view never owns or frees memory; it is valid as long as the buffer it points into (a
// graph's arena, for a model's inputs and outputs). Row-major ("C order") with explicit
// strides in elements, at most 4 dimensions, so it is trivially copyable and never allocates.
#pragma once

#include <array>
#include <cassert>
#include <cstddef>
#include <cstdint>
#include <initializer_list>

namespace anomnovic::runtime {

inline constexpr int kMaxTensorRank = 4;

template <class T>
struct BasicTensorView {
  T* data = nullptr;
  int rank = 0;
  std::array<std::int64_t, kMaxTensorRank> shape{};
  std::array<std::int64_t, kMaxTensorRank> strides{};  // elements

  // A contiguous row-major view of `dims`.
  static BasicTensorView contiguous(T* data, std::initializer_list<std::int64_t> dims) noexcept {
    BasicTensorView v;
    v.data = data;
    v.rank = static_cast<int>(dims.size());
    assert(v.rank <= kMaxTensorRank);
    int i = 0;
    for (std::int64_t d : dims) v.shape[i++] = d;
    std::int64_t stride = 1;
    for (int k = v.rank - 1; k >= 0; --k) {
      v.strides[k] = stride;
      stride *= v.shape[k];
    }
    return v;
  }

  std::int64_t numel() const noexcept {
    std::int64_t n = 1;
    for (int k = 0; k < rank; ++k) n *= shape[k];
    return n;
  }
  bool is_contiguous() const noexcept {
    std::int64_t stride = 1;
    for (int k = rank - 1; k >= 0; --k) {
      if (strides[k] != stride) return false;
      stride *= shape[k];
    }
    return true;
  }
  // The sub-tensor at index i of the first dimension (one batch item).
  BasicTensorView operator[](std::int64_t i) const noexcept {
    assert(rank >= 1 && i >= 0 && i < shape[0]);
    BasicTensorView v;
    v.data = data + i * strides[0];
    v.rank = rank - 1;
    for (int k = 1; k < rank; ++k) {
      v.shape[k - 1] = shape[k];
      v.strides[k - 1] = strides[k];
    }
    return v;
  }
};

using TensorView = BasicTensorView<float>;
using ConstTensorView = BasicTensorView<const float>;

}  // namespace anomnovic::runtime
