// safetensors.hpp: read (mmap) and write safetensors files, and check them against a
// model's expected tensors.
//
// Format: u64 little-endian header length N, N bytes of JSON
//   {"name": {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}, ...,
//    "__metadata__": {"k": "v"}}
// then the data section; offsets are relative to the data section's start.
//
// open() checks every header field in 64-bit arithmetic before any tensor is touched:
// header length within the file, JSON well-formed, each entry's dtype known, shape
// non-negative with no overflow in numel * dtype size, offsets ordered, inside the data
// section, equal to numel * dtype size, and no two tensors overlapping. Any violation is
// an Error naming the file and the tensor, with expected vs got.
//
//   auto st = SafeTensors::open("model.safetensors");
//   if (auto r = check_tensors(*st, expected_specs); !r) die(r.error().message);
//   st->read_f32(*st->find("cls_token"), dst);   // converts F16/BF16 to f32
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime {

enum class DType : int { kF32 = 0, kF16, kBF16, kF64, kI64, kI32, kI16, kI8, kU8, kBool };

const char* to_string(DType d) noexcept;   // safetensors spelling: "F32", "BF16", ...
std::size_t dtype_size(DType d) noexcept;  // bytes per element

struct TensorInfo {
  std::string name;
  DType dtype = DType::kF32;
  std::vector<std::int64_t> shape;
  std::uint64_t begin = 0;  // byte offsets in the data section
  std::uint64_t end = 0;
  std::int64_t numel() const noexcept;
};

// What a model expects of one tensor. Accepted dtypes are F32, F16 and BF16.
struct TensorSpec {
  std::string name;
  std::vector<std::int64_t> shape;
};

class SafeTensors {
 public:
  // Maps the file read-only and validates the header (see above).
  static Expected<SafeTensors> open(const std::string& path);

  SafeTensors(SafeTensors&& other) noexcept;
  SafeTensors& operator=(SafeTensors&& other) noexcept;
  SafeTensors(const SafeTensors&) = delete;
  SafeTensors& operator=(const SafeTensors&) = delete;
  ~SafeTensors();

  const std::string& path() const noexcept { return path_; }
  const std::vector<TensorInfo>& tensors() const noexcept { return tensors_; }  // file order
  const std::map<std::string, std::string>& metadata() const noexcept { return metadata_; }
  const TensorInfo* find(std::string_view name) const noexcept;
  std::span<const std::byte> bytes(const TensorInfo& t) const noexcept;

  // Converts to f32 into dst (t.numel() floats). F32, F16 and BF16 only; anything else
  // is an Error naming the tensor and its dtype.
  Result read_f32(const TensorInfo& t, float* dst) const;
  // Convenience: find + shape check + read_f32.
  Result read_f32(std::string_view name, std::span<const std::int64_t> shape, float* dst) const;

 private:
  SafeTensors() = default;
  std::string path_;
  const std::byte* map_ = nullptr;
  std::size_t map_size_ = 0;
  const std::byte* data_ = nullptr;  // start of the data section
  std::vector<TensorInfo> tensors_;
  std::map<std::string, std::string> metadata_;
};

// Every expected tensor present with the expected shape and an accepted dtype, and no
// tensor in the file that is not expected. The first problem found is returned, naming
// the file, the tensor and expected vs got (missing, unexpected, shape, dtype).
Result check_tensors(const SafeTensors& st, std::span<const TensorSpec> expected);

// One tensor to write. data points to numel * dtype_size bytes, little-endian.
struct TensorWrite {
  std::string name;
  DType dtype = DType::kF32;
  std::vector<std::int64_t> shape;
  const void* data = nullptr;
};

// Writes a safetensors file (header padded to 8 bytes, tensors in the given order).
// Writes to path + ".tmp" then renames, so a failed write leaves nothing behind.
Result write_safetensors(const std::string& path, std::span<const TensorWrite> tensors,
                         const std::map<std::string, std::string>& metadata = {});

}  // namespace anomnovic::runtime
