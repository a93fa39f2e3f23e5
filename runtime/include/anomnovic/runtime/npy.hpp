// npy.hpp: NumPy .npy files (format 1.0/2.0), float32 C-order, for `anomnovic infer` outputs
// and test fixtures.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

struct NpyArray {
  std::vector<std::int64_t> shape;
  std::vector<float> data;  // C-order
};

// Writes '<f4' C-order; to path + ".tmp" then renames.
Result write_npy_f32(const std::string& path, std::span<const std::int64_t> shape,
                     const float* data);
// Reads '<f4' (and '<f8', converted) C-order arrays; anything else is an Error naming the
// file and the field (descr, fortran_order, shape) with expected vs got.
Expected<NpyArray> read_npy_f32(const std::string& path);

}  // namespace anomnovic::runtime
