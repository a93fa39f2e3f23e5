// safetensors.cpp: mmap reader, checker and writer for safetensors files.
//
// Reader: every size and offset in the header is checked in 64-bit unsigned arithmetic with
// explicit overflow checks before any tensor byte is touched, so a hostile or truncated file
// gives an Error, never a read outside the mapping. Status codes used by open():
//   kNotFound       file missing; a tensor entry without dtype / shape / data_offsets
//   kIoError        open / stat / mmap failures, not a regular file
//   kOutOfRange     file shorter than 8 bytes; header length past the end of the file or over
//                   the 100 MiB limit; numel * dtype size overflowing 64 bits; data_offsets end
//                   past the end of the data section (a truncated file)
//   kParseError     header not JSON, not an object, duplicate keys, nesting too deep, an entry
//                   or field of the wrong type, data_offsets not [begin <= end], data_offsets
//                   size not equal to numel * dtype size, overlapping tensors, bad __metadata__
//   kUnexpected     an entry field other than dtype, shape, data_offsets
//   kDTypeMismatch  dtype string unknown to the safetensors format
//   kUnsupported    dtype valid in safetensors but not representable here (F8_*, U16, ...)
// Gaps between tensors and bytes after the last tensor are allowed (the official reader is
// stricter); overlaps are not. Zero-element tensors and an empty data section are allowed.
//
// A file truncated by another process while it is mapped can still raise SIGBUS on access;
// that is a property of mmap and out of scope.
#include "anomnovic/runtime/safetensors.hpp"

#include <sys/mman.h>

#include <algorithm>
#include <bit>
#include <cstring>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <unordered_set>
#include <utility>

#include "file_io_internal.hpp"

namespace anomnovic::runtime {

static_assert(std::endian::native == std::endian::little,
              "safetensors data is little-endian; this reader assumes a little-endian host");

namespace {

using Json = nlohmann::ordered_json;
using detail::quote_name;
using detail::shape_to_string;

constexpr std::uint64_t kMaxHeaderBytes = 100ull << 20;  // 100 MiB
constexpr int kMaxJsonDepth = 3;  // {name: {field: [dims]}}: objects/arrays start at depth <= 2

constexpr DType kAllDTypes[] = {DType::kF32, DType::kF16, DType::kBF16, DType::kF64, DType::kI64,
                                DType::kI32, DType::kI16, DType::kI8,   DType::kU8,  DType::kBool};

bool parse_dtype(std::string_view s, DType* out) noexcept {
  for (const DType d : kAllDTypes) {
    if (s == to_string(d)) {
      *out = d;
      return true;
    }
  }
  return false;
}

// Valid safetensors dtypes that this runtime cannot represent.
bool is_foreign_safetensors_dtype(std::string_view s) noexcept {
  constexpr std::string_view kForeign[] = {"F8_E4M3", "F8_E5M2", "F8_E8M0", "F6_E2M3", "F6_E3M2",
                                           "F4",      "U16",     "U32",     "U64",     "C64"};
  return std::find(std::begin(kForeign), std::end(kForeign), s) != std::end(kForeign);
}

bool is_float_dtype(DType d) noexcept {
  return d == DType::kF32 || d == DType::kF16 || d == DType::kBF16;
}

// A JSON value for a message: its type and at most 60 characters of its text.
std::string describe(const Json& j) {
  std::string text = j.dump(-1, ' ', false, Json::error_handler_t::replace);
  if (text.size() > 60) text = text.substr(0, 57) + "...";
  return std::string(j.type_name()) + " " + text;
}

bool mul_u64(std::uint64_t a, std::uint64_t b, std::uint64_t* out) noexcept {
  return !__builtin_mul_overflow(a, b, out);
}

// Exact IEEE binary16 -> binary32, including subnormals, infinities and NaN payloads.
// Branch-free (selects) so that the conversion loop vectorizes. A subnormal or zero
// mant * 2^-24 is computed as (2^-14 + mant * 2^-24) - 2^-14, exact by Sterbenz, and the
// result is a normal binary32 number, so FTZ/DAZ modes do not change it.
inline float f16_to_f32(std::uint16_t h) noexcept {
  const std::uint32_t em = static_cast<std::uint32_t>(h & 0x7fffu) << 13;  // exponent, mantissa
  const std::uint32_t exp = em & 0x0f800000u;
  const std::uint32_t normal = em + ((127u - 15u) << 23);
  const std::uint32_t inf_nan = em + ((255u - 31u) << 23);
  const float sub = std::bit_cast<float>(em + (113u << 23)) - 0x1p-14f;
  std::uint32_t bits = exp == 0x0f800000u ? inf_nan : normal;
  bits = exp == 0 ? std::bit_cast<std::uint32_t>(sub) : bits;
  return std::bit_cast<float>(bits | (static_cast<std::uint32_t>(h & 0x8000u) << 16));
}

// A SAX handler that only records the first syntax error, for a readable message after the
// DOM parse (which runs with exceptions off) has failed.
class SyntaxErrorSax final : public nlohmann::json_sax<Json> {
 public:
  bool null() override { return true; }
  bool boolean(bool) override { return true; }
  bool number_integer(number_integer_t) override { return true; }
  bool number_unsigned(number_unsigned_t) override { return true; }
  bool number_float(number_float_t, const string_t&) override { return true; }
  bool string(string_t&) override { return true; }
  bool binary(binary_t&) override { return true; }
  bool start_object(std::size_t) override { return true; }
  bool key(string_t&) override { return true; }
  bool end_object() override { return true; }
  bool start_array(std::size_t) override { return true; }
  bool end_array() override { return true; }
  bool parse_error(std::size_t, const std::string&,
                   const nlohmann::detail::exception& ex) override {
    message = ex.what();
    if (message.size() > 240) message = message.substr(0, 237) + "...";
    return false;
  }
  std::string message;
};

struct ParsedHeader {
  std::vector<TensorInfo> tensors;
  std::map<std::string, std::string> metadata;
};

Error header_error(Status code, const std::string& path, const std::string& what) {
  return make_error(code, path + ": " + what);
}

Error tensor_error(Status code, const std::string& path, const std::string& name,
                   const std::string& what) {
  return make_error(code, path + ": tensor " + quote_name(name) + ": " + what);
}

Result parse_entry(const std::string& path, const std::string& name, const Json& entry,
                   std::uint64_t data_size, TensorInfo* out) {
  if (!entry.is_object()) {
    return tensor_error(
        Status::kParseError, path, name,
        "entry is " + describe(entry) + ", expected an object with dtype, shape, data_offsets");
  }
  for (auto it = entry.begin(); it != entry.end(); ++it) {
    if (it.key() != "dtype" && it.key() != "shape" && it.key() != "data_offsets") {
      return tensor_error(
          Status::kUnexpected, path, name,
          "unexpected field " + quote_name(it.key()) + " (expected dtype, shape, data_offsets)");
    }
  }
  for (const char* field : {"dtype", "shape", "data_offsets"}) {
    if (!entry.contains(field)) {
      return tensor_error(Status::kNotFound, path, name,
                          std::string("missing field '") + field + "'");
    }
  }
  out->name = name;

  // dtype
  const Json& dtype = entry["dtype"];
  if (!dtype.is_string()) {
    return tensor_error(Status::kParseError, path, name,
                        "dtype is " + describe(dtype) + ", expected a string such as \"F32\"");
  }
  const std::string& dtype_text = *dtype.get_ptr<const Json::string_t*>();
  if (!parse_dtype(dtype_text, &out->dtype)) {
    if (is_foreign_safetensors_dtype(dtype_text)) {
      return tensor_error(Status::kUnsupported, path, name,
                          "dtype " + dtype_text + " is not supported by this runtime");
    }
    return tensor_error(Status::kDTypeMismatch, path, name,
                        "unknown dtype " + quote_name(dtype_text) +
                            " (known: F32, F16, BF16, F64, I64, I32, I16, I8, U8, BOOL)");
  }

  // shape
  const Json& shape = entry["shape"];
  if (!shape.is_array()) {
    return tensor_error(Status::kParseError, path, name,
                        "shape is " + describe(shape) + ", expected an array of integers");
  }
  out->shape.clear();
  out->shape.reserve(shape.size());
  std::uint64_t numel = 1;
  bool numel_overflow = false;
  for (std::size_t i = 0; i < shape.size(); ++i) {
    const Json& d = shape[i];
    if (!d.is_number_unsigned()) {
      return tensor_error(Status::kParseError, path, name,
                          "shape dimension " + std::to_string(i) + " is " + describe(d) +
                              ", expected a non-negative integer");
    }
    const std::uint64_t v = *d.get_ptr<const Json::number_unsigned_t*>();
    if (v > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
      return tensor_error(Status::kOutOfRange, path, name,
                          "shape dimension " + std::to_string(i) + " is " + std::to_string(v) +
                              ", more than 2^63 - 1");
    }
    out->shape.push_back(static_cast<std::int64_t>(v));
    if (!mul_u64(numel, v, &numel)) numel_overflow = true;
  }
  const std::uint64_t esize = dtype_size(out->dtype);
  std::uint64_t nbytes = 0;
  if (numel_overflow ||
      numel > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max()) ||
      !mul_u64(numel, esize, &nbytes)) {
    return tensor_error(Status::kOutOfRange, path, name,
                        "shape " + shape_to_string(out->shape) + " " + dtype_text +
                            " needs more than 2^63 elements or 2^64 bytes");
  }

  // data_offsets
  const Json& offsets = entry["data_offsets"];
  if (!offsets.is_array() || offsets.size() != 2 || !offsets[0].is_number_unsigned() ||
      !offsets[1].is_number_unsigned()) {
    return tensor_error(Status::kParseError, path, name,
                        "data_offsets is " + describe(offsets) +
                            ", expected [begin, end] with non-negative integers");
  }
  const std::uint64_t begin = *offsets[0].get_ptr<const Json::number_unsigned_t*>();
  const std::uint64_t end = *offsets[1].get_ptr<const Json::number_unsigned_t*>();
  const std::string offsets_text =
      "data_offsets [" + std::to_string(begin) + ", " + std::to_string(end) + "]";
  if (begin > end) {
    return tensor_error(Status::kParseError, path, name,
                        offsets_text + " are not ordered (begin > end)");
  }
  if (end - begin != nbytes) {
    return tensor_error(Status::kParseError, path, name,
                        offsets_text + " hold " + std::to_string(end - begin) + " bytes, shape " +
                            shape_to_string(out->shape) + " " + dtype_text + " needs " +
                            std::to_string(nbytes));
  }
  if (end > data_size) {
    return tensor_error(Status::kOutOfRange, path, name,
                        offsets_text + " end past the data section, which holds " +
                            std::to_string(data_size) + " bytes (file truncated?)");
  }
  out->begin = begin;
  out->end = end;
  return {};
}

Result parse_metadata(const std::string& path, const Json& meta,
                      std::map<std::string, std::string>* out) {
  if (!meta.is_object()) {
    return header_error(Status::kParseError, path,
                        "__metadata__ is " + describe(meta) + ", expected an object of strings");
  }
  for (auto it = meta.begin(); it != meta.end(); ++it) {
    if (!it.value().is_string()) {
      return header_error(Status::kParseError, path,
                          "__metadata__ value of " + quote_name(it.key()) + " is " +
                              describe(it.value()) + ", expected a string");
    }
    (*out)[it.key()] = *it.value().get_ptr<const Json::string_t*>();
  }
  return {};
}

// Validates the whole file image [map, map + size) and fills *out. On success the data
// section is [map + 8 + N, map + size).
Result parse_file(const std::string& path, const std::byte* map, std::uint64_t size,
                  std::uint64_t* header_bytes, ParsedHeader* out) {
  if (size < 8) {
    return header_error(Status::kOutOfRange, path,
                        "file is " + std::to_string(size) +
                            " bytes, shorter than the 8-byte header length (truncated?)");
  }
  std::uint64_t n = 0;
  std::memcpy(&n, map, sizeof(n));
  if (n > kMaxHeaderBytes) {
    return header_error(Status::kOutOfRange, path,
                        "header length " + std::to_string(n) + " exceeds the limit of " +
                            std::to_string(kMaxHeaderBytes) + " bytes (not a safetensors file?)");
  }
  if (n > size - 8) {
    return header_error(Status::kOutOfRange, path,
                        "header length " + std::to_string(n) + " runs past the end of the file (" +
                            std::to_string(size) + " bytes, so at most " +
                            std::to_string(size - 8) + " header bytes; truncated?)");
  }
  *header_bytes = n;
  const std::uint64_t data_size = size - 8 - n;
  const char* first = reinterpret_cast<const char*>(map + 8);
  const char* last = first + n;

  // Track keys per object (duplicates) and depth (a hostile header cannot build a deep DOM).
  std::vector<std::set<std::string>> keys;
  std::string duplicate;
  bool too_deep = false;
  Json::parser_callback_t callback = [&](int depth, Json::parse_event_t event, Json& parsed) {
    if (too_deep) return false;
    switch (event) {
      case Json::parse_event_t::object_start:
      case Json::parse_event_t::array_start:
        if (depth >= kMaxJsonDepth) {
          too_deep = true;
          return false;
        }
        if (event == Json::parse_event_t::object_start) keys.emplace_back();
        return true;
      case Json::parse_event_t::object_end:
        if (!keys.empty()) keys.pop_back();
        return true;
      case Json::parse_event_t::key:
        if (const auto* k = parsed.get_ptr<const Json::string_t*>();
            k != nullptr && !keys.empty() && !keys.back().insert(*k).second && duplicate.empty()) {
          duplicate = *k;
        }
        return true;
      default:
        return true;
    }
  };
  Json j = Json::parse(first, last, callback, /*allow_exceptions=*/false);
  if (too_deep) {
    return header_error(Status::kParseError, path,
                        "header JSON nests deeper than {name: {field: [..]}}");
  }
  if (j.is_discarded()) {
    SyntaxErrorSax sax;
    Json::sax_parse(first, last, &sax);
    return header_error(Status::kParseError, path,
                        "header (" + std::to_string(n) + " bytes) is not valid JSON: " +
                            (sax.message.empty() ? std::string("parse failed") : sax.message));
  }
  if (!duplicate.empty()) {
    return header_error(Status::kParseError, path,
                        "header has duplicate key " + quote_name(duplicate));
  }
  if (!j.is_object()) {
    return header_error(Status::kParseError, path,
                        "header is " + describe(j) + ", expected a JSON object");
  }

  out->tensors.reserve(j.size());
  for (auto it = j.begin(); it != j.end(); ++it) {
    if (it.key() == "__metadata__") {
      if (Result r = parse_metadata(path, it.value(), &out->metadata); !r) return r;
      continue;
    }
    TensorInfo info;
    if (Result r = parse_entry(path, it.key(), it.value(), data_size, &info); !r) return r;
    out->tensors.push_back(std::move(info));
  }

  // Overlap: sort non-empty tensors by begin; each must start at or after the previous end.
  std::vector<const TensorInfo*> order;
  order.reserve(out->tensors.size());
  for (const TensorInfo& t : out->tensors) {
    if (t.end > t.begin) order.push_back(&t);
  }
  std::sort(order.begin(), order.end(), [](const TensorInfo* a, const TensorInfo* b) {
    return a->begin != b->begin ? a->begin < b->begin : a->end < b->end;
  });
  for (std::size_t i = 1; i < order.size(); ++i) {
    const TensorInfo& a = *order[i - 1];
    const TensorInfo& b = *order[i];
    if (b.begin < a.end) {
      return header_error(Status::kParseError, path,
                          "tensors " + quote_name(a.name) + " (data_offsets [" +
                              std::to_string(a.begin) + ", " + std::to_string(a.end) + "]) and " +
                              quote_name(b.name) + " (data_offsets [" + std::to_string(b.begin) +
                              ", " + std::to_string(b.end) + "]) overlap");
    }
  }
  return {};
}

bool valid_utf8(std::string_view s) noexcept {
  std::size_t i = 0;
  while (i < s.size()) {
    const auto c = static_cast<unsigned char>(s[i]);
    std::size_t len = 0;
    std::uint32_t cp = 0;
    if (c < 0x80) {
      ++i;
      continue;
    } else if ((c & 0xe0) == 0xc0) {
      len = 2;
      cp = c & 0x1f;
    } else if ((c & 0xf0) == 0xe0) {
      len = 3;
      cp = c & 0x0f;
    } else if ((c & 0xf8) == 0xf0) {
      len = 4;
      cp = c & 0x07;
    } else {
      return false;
    }
    if (s.size() - i < len) return false;
    for (std::size_t k = 1; k < len; ++k) {
      const auto cc = static_cast<unsigned char>(s[i + k]);
      if ((cc & 0xc0) != 0x80) return false;
      cp = (cp << 6) | (cc & 0x3f);
    }
    const std::uint32_t min_cp[] = {0, 0, 0x80, 0x800, 0x10000};
    if (cp < min_cp[len] || cp > 0x10ffff || (cp >= 0xd800 && cp <= 0xdfff)) return false;
    i += len;
  }
  return true;
}

}  // namespace

const char* to_string(DType d) noexcept {
  switch (d) {
    case DType::kF32:
      return "F32";
    case DType::kF16:
      return "F16";
    case DType::kBF16:
      return "BF16";
    case DType::kF64:
      return "F64";
    case DType::kI64:
      return "I64";
    case DType::kI32:
      return "I32";
    case DType::kI16:
      return "I16";
    case DType::kI8:
      return "I8";
    case DType::kU8:
      return "U8";
    case DType::kBool:
      return "BOOL";
  }
  return "?";
}

std::size_t dtype_size(DType d) noexcept {
  switch (d) {
    case DType::kF64:
    case DType::kI64:
      return 8;
    case DType::kF32:
    case DType::kI32:
      return 4;
    case DType::kF16:
    case DType::kBF16:
    case DType::kI16:
      return 2;
    case DType::kI8:
    case DType::kU8:
    case DType::kBool:
      return 1;
  }
  return 0;
}

// -1 when a dimension is negative or the product overflows (only possible for a TensorInfo
// not produced by SafeTensors::open()).
std::int64_t TensorInfo::numel() const noexcept {
  std::int64_t n = 1;
  for (const std::int64_t d : shape) {
    if (d < 0 || __builtin_mul_overflow(n, d, &n)) return -1;
  }
  return n;
}

Expected<SafeTensors> SafeTensors::open(const std::string& path) {
  detail::FileDescriptor fd;
  std::uint64_t size = 0;
  if (Result r = detail::open_regular_file(path, &fd, &size); !r) return r.error();
  if (size < 8) {
    return make_error(Status::kOutOfRange,
                      path + ": file is " + std::to_string(size) +
                          " bytes, shorter than the 8-byte header length (truncated?)");
  }
  if (size > std::numeric_limits<std::size_t>::max()) {
    return make_error(Status::kOutOfRange, path + ": file too large to map");
  }
  void* p = ::mmap(nullptr, static_cast<std::size_t>(size), PROT_READ, MAP_PRIVATE, fd.get(), 0);
  if (p == MAP_FAILED) {
    return make_error(Status::kIoError, path + ": mmap of " + std::to_string(size) +
                                            " bytes failed: " + detail::errno_text(errno));
  }
  SafeTensors st;  // owns the mapping from here on, also on the error paths below
  st.path_ = path;
  st.map_ = static_cast<const std::byte*>(p);
  st.map_size_ = static_cast<std::size_t>(size);

  ParsedHeader parsed;
  std::uint64_t header_bytes = 0;
  if (Result r = parse_file(path, st.map_, size, &header_bytes, &parsed); !r) return r.error();
  st.data_ = st.map_ + 8 + header_bytes;
  st.tensors_ = std::move(parsed.tensors);
  st.metadata_ = std::move(parsed.metadata);
  return st;
}

SafeTensors::SafeTensors(SafeTensors&& other) noexcept
    : path_(std::move(other.path_)),
      map_(std::exchange(other.map_, nullptr)),
      map_size_(std::exchange(other.map_size_, 0)),
      data_(std::exchange(other.data_, nullptr)),
      tensors_(std::move(other.tensors_)),
      metadata_(std::move(other.metadata_)) {
  other.tensors_.clear();
  other.metadata_.clear();
}

SafeTensors& SafeTensors::operator=(SafeTensors&& other) noexcept {
  if (this != &other) {
    if (map_ != nullptr) ::munmap(const_cast<std::byte*>(map_), map_size_);
    path_ = std::move(other.path_);
    map_ = std::exchange(other.map_, nullptr);
    map_size_ = std::exchange(other.map_size_, 0);
    data_ = std::exchange(other.data_, nullptr);
    tensors_ = std::move(other.tensors_);
    metadata_ = std::move(other.metadata_);
    other.tensors_.clear();
    other.metadata_.clear();
  }
  return *this;
}

SafeTensors::~SafeTensors() {
  if (map_ != nullptr) ::munmap(const_cast<std::byte*>(map_), map_size_);
}

const TensorInfo* SafeTensors::find(std::string_view name) const noexcept {
  for (const TensorInfo& t : tensors_) {
    if (t.name == name) return &t;
  }
  return nullptr;
}

std::span<const std::byte> SafeTensors::bytes(const TensorInfo& t) const noexcept {
  if (data_ == nullptr) return {};
  const auto data_size = static_cast<std::uint64_t>(map_ + map_size_ - data_);
  if (t.begin > t.end || t.end > data_size) return {};
  return {data_ + t.begin, static_cast<std::size_t>(t.end - t.begin)};
}

Result SafeTensors::read_f32(const TensorInfo& t, float* dst) const {
  if (!is_float_dtype(t.dtype)) {
    return tensor_error(Status::kDTypeMismatch, path_, t.name,
                        std::string("dtype ") + to_string(t.dtype) +
                            " cannot be read as f32 (accepted: F32, F16, BF16)");
  }
  const std::int64_t numel = t.numel();
  const std::size_t esize = dtype_size(t.dtype);
  const std::span<const std::byte> src = bytes(t);
  std::uint64_t need = 0;
  if (numel < 0 || !mul_u64(static_cast<std::uint64_t>(numel), esize, &need) ||
      src.size() != need || (need > 0 && src.data() == nullptr)) {
    return tensor_error(Status::kInvalidArgument, path_, t.name,
                        "shape " + shape_to_string(t.shape) + " and data_offsets [" +
                            std::to_string(t.begin) + ", " + std::to_string(t.end) +
                            "] do not match this file's data (TensorInfo from another file?)");
  }
  if (numel == 0) return {};
  if (dst == nullptr) {
    return tensor_error(Status::kInvalidArgument, path_, t.name, "destination is null");
  }
  const auto n = static_cast<std::size_t>(numel);
  const std::byte* s = src.data();
  switch (t.dtype) {
    case DType::kF32:
      std::memcpy(dst, s, n * sizeof(float));
      break;
    case DType::kF16:
      for (std::size_t i = 0; i < n; ++i) {
        std::uint16_t h;
        std::memcpy(&h, s + 2 * i, 2);
        dst[i] = f16_to_f32(h);
      }
      break;
    case DType::kBF16:
      for (std::size_t i = 0; i < n; ++i) {
        std::uint16_t h;
        std::memcpy(&h, s + 2 * i, 2);
        dst[i] = std::bit_cast<float>(static_cast<std::uint32_t>(h) << 16);
      }
      break;
    default:
      break;  // excluded above
  }
  return {};
}

Result SafeTensors::read_f32(std::string_view name, std::span<const std::int64_t> shape,
                             float* dst) const {
  const TensorInfo* t = find(name);
  if (t == nullptr) {
    return make_error(Status::kNotFound, path_ + ": missing tensor " +
                                             quote_name(std::string(name)) + " (expected shape " +
                                             shape_to_string(shape) + ")");
  }
  if (!std::equal(t->shape.begin(), t->shape.end(), shape.begin(), shape.end())) {
    return tensor_error(
        Status::kShapeMismatch, path_, t->name,
        "expected shape " + shape_to_string(shape) + ", got " + shape_to_string(t->shape));
  }
  return read_f32(*t, dst);
}

// Problems are checked in a fixed order: each expected tensor in the order given (missing,
// then shape, then dtype), then tensors not expected, in file order. The first is returned;
// its message ends with the number of further problems, if any.
Result check_tensors(const SafeTensors& st, std::span<const TensorSpec> expected) {
  Error first;
  std::size_t problems = 0;
  auto note = [&](Status code, const std::string& message) {
    if (problems++ == 0) first = make_error(code, st.path() + ": " + message);
  };
  std::unordered_set<std::string_view> expected_names;
  expected_names.reserve(expected.size());
  for (const TensorSpec& spec : expected) {
    expected_names.insert(spec.name);
    const TensorInfo* t = st.find(spec.name);
    if (t == nullptr) {
      note(Status::kNotFound, "missing tensor " + quote_name(spec.name) + " (expected shape " +
                                  shape_to_string(spec.shape) + ")");
      continue;
    }
    if (t->shape != spec.shape) {
      note(Status::kShapeMismatch, "tensor " + quote_name(spec.name) + ": expected shape " +
                                       shape_to_string(spec.shape) + ", got " +
                                       shape_to_string(t->shape));
      continue;
    }
    if (!is_float_dtype(t->dtype)) {
      note(Status::kDTypeMismatch, "tensor " + quote_name(spec.name) + ": dtype " +
                                       to_string(t->dtype) +
                                       " not accepted (expected F32, F16 or BF16)");
    }
  }
  for (const TensorInfo& t : st.tensors()) {
    if (expected_names.count(t.name) == 0) {
      note(Status::kUnexpected, "unexpected tensor " + quote_name(t.name) + " (shape " +
                                    shape_to_string(t.shape) + ", " + to_string(t.dtype) +
                                    ") not used by the model");
    }
  }
  if (problems == 0) return {};
  if (problems > 1) {
    first.message +=
        " (and " + std::to_string(problems - 1) + " more problem" + (problems > 2 ? "s" : "") + ")";
  }
  return first;
}

Result write_safetensors(const std::string& path, std::span<const TensorWrite> tensors,
                         const std::map<std::string, std::string>& metadata) {
  Json header = Json::object();
  if (!metadata.empty()) {
    Json meta = Json::object();
    for (const auto& [k, v] : metadata) {
      if (!valid_utf8(k) || !valid_utf8(v)) {
        return make_error(Status::kInvalidArgument,
                          path + ": __metadata__ entry " + quote_name(k) + " is not valid UTF-8");
      }
      meta[k] = v;
    }
    header["__metadata__"] = std::move(meta);
  }
  std::set<std::string_view> names;
  std::uint64_t offset = 0;
  for (const TensorWrite& t : tensors) {
    if (t.name == "__metadata__" || !valid_utf8(t.name)) {
      return make_error(Status::kInvalidArgument, path + ": tensor name " + quote_name(t.name) +
                                                      " is reserved or not valid UTF-8");
    }
    if (!names.insert(t.name).second) {
      return make_error(Status::kInvalidArgument,
                        path + ": tensor " + quote_name(t.name) + " is given twice");
    }
    const std::size_t esize = dtype_size(t.dtype);
    if (esize == 0) {
      return tensor_error(Status::kInvalidArgument, path, t.name,
                          "invalid dtype value " + std::to_string(static_cast<int>(t.dtype)));
    }
    std::uint64_t numel = 1;
    for (const std::int64_t d : t.shape) {
      if (d < 0 || !mul_u64(numel, static_cast<std::uint64_t>(d), &numel)) {
        return tensor_error(Status::kInvalidArgument, path, t.name,
                            "invalid shape " + shape_to_string(t.shape));
      }
    }
    std::uint64_t nbytes = 0;
    if (!mul_u64(numel, esize, &nbytes) || offset + nbytes < offset) {
      return tensor_error(Status::kInvalidArgument, path, t.name,
                          "shape " + shape_to_string(t.shape) + " is too large");
    }
    if (nbytes > 0 && t.data == nullptr) {
      return tensor_error(Status::kInvalidArgument, path, t.name, "data is null");
    }
    Json entry = Json::object();
    entry["dtype"] = to_string(t.dtype);
    entry["shape"] = t.shape;
    entry["data_offsets"] = {offset, offset + nbytes};
    header[t.name] = std::move(entry);
    offset += nbytes;
  }
  std::string text = header.dump();
  text.append((8 - text.size() % 8) % 8, ' ');
  const std::uint64_t n = text.size();

  detail::AtomicFileWriter out;
  if (Result r = out.open(path); !r) return r;
  if (Result r = out.write(&n, sizeof(n)); !r) return r;
  if (Result r = out.write(text.data(), text.size()); !r) return r;
  for (const TensorWrite& t : tensors) {
    std::uint64_t numel = 1;
    for (const std::int64_t d : t.shape) numel *= static_cast<std::uint64_t>(d);
    const std::uint64_t nbytes = numel * dtype_size(t.dtype);
    if (nbytes == 0) continue;
    if (Result r = out.write(t.data, static_cast<std::size_t>(nbytes)); !r) return r;
  }
  return out.commit();
}

}  // namespace anomnovic::runtime
