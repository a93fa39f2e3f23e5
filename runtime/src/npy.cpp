// npy.cpp: NumPy .npy reader ('<f4', '<f8'; format 1.0 and 2.0; C order) and '<f4' writer.
//
// Reader Status codes: kNotFound / kIoError (file), kOutOfRange (file shorter than the
// preamble, header length past the end, truncated data, shape overflow), kParseError (magic,
// header dict syntax, trailing bytes after the data), kUnsupported (version other than 1.x /
// 2.x, fortran_order True), kDTypeMismatch (descr), kNotFound / kUnexpected (missing or unknown
// header key). Every message names the file and the field with expected vs got.
#include "anomnovic/runtime/npy.hpp"

#include <algorithm>
#include <bit>
#include <cstring>
#include <limits>
#include <string_view>

#include "file_io_internal.hpp"

namespace anomnovic::runtime {

static_assert(std::endian::native == std::endian::little,
              "npy '<f4' data is little-endian; this code assumes a little-endian host");

namespace {

using detail::shape_to_string;

constexpr char kMagic[] = "\x93NUMPY";  // 6 bytes
constexpr std::size_t kMagicBytes = 6;

std::string hex_bytes(const unsigned char* p, std::size_t n) {
  static const char* kHex = "0123456789abcdef";
  std::string s;
  for (std::size_t i = 0; i < n; ++i) {
    if (i) s += ' ';
    s += kHex[p[i] >> 4];
    s += kHex[p[i] & 15];
  }
  return s;
}

// Short printable excerpt of the header text for messages.
std::string excerpt(std::string_view s) {
  std::string out;
  for (const char c : s.substr(0, 80)) {
    out += (c >= 32 && c < 127) ? c : '?';
  }
  if (s.size() > 80) out += "...";
  return out;
}

// A tiny parser for the header: a Python dict literal with the keys 'descr' (str),
// 'fortran_order' (True/False) and 'shape' (tuple of ints), in any order.
class HeaderParser {
 public:
  HeaderParser(const std::string& path, std::string_view text) : path_(path), s_(text) {}

  Result parse(std::string* descr, bool* fortran_order, std::vector<std::int64_t>* shape) {
    bool have_descr = false, have_fortran = false, have_shape = false;
    skip_ws();
    if (!eat('{')) return syntax("expected '{' at the start of the header dict");
    for (;;) {
      skip_ws();
      if (eat('}')) break;
      std::string key;
      if (!parse_string(&key)) return syntax("expected a quoted key");
      skip_ws();
      if (!eat(':')) return syntax("expected ':' after key '" + key + "'");
      skip_ws();
      if (key == "descr") {
        if (have_descr) return syntax("duplicate key 'descr'");
        have_descr = true;
        if (!parse_string(descr)) return field("descr", "expected a quoted string");
      } else if (key == "fortran_order") {
        if (have_fortran) return syntax("duplicate key 'fortran_order'");
        have_fortran = true;
        if (starts("True")) {
          *fortran_order = true;
          pos_ += 4;
        } else if (starts("False")) {
          *fortran_order = false;
          pos_ += 5;
        } else {
          return field("fortran_order",
                       "expected True or False, got '" + excerpt(s_.substr(pos_, 8)) + "'");
        }
      } else if (key == "shape") {
        if (have_shape) return syntax("duplicate key 'shape'");
        have_shape = true;
        if (Result r = parse_shape(shape); !r) return r;
      } else {
        return make_error(Status::kUnexpected, path_ + ": header: unexpected key '" + excerpt(key) +
                                                   "' (expected descr, fortran_order, shape)");
      }
      skip_ws();
      if (eat(',')) continue;
      skip_ws();
      if (eat('}')) break;
      return syntax("expected ',' or '}' after the value of '" + key + "'");
    }
    skip_ws();
    if (pos_ != s_.size()) return syntax("unexpected text after the header dict");
    for (const auto& [have, name] :
         {std::pair{have_descr, "descr"}, std::pair{have_fortran, "fortran_order"},
          std::pair{have_shape, "shape"}}) {
      if (!have) {
        return make_error(Status::kNotFound,
                          path_ + ": header: missing key '" + name + "' in '" + excerpt(s_) + "'");
      }
    }
    return {};
  }

 private:
  Error syntax(const std::string& what) const {
    return make_error(Status::kParseError, path_ + ": header: " + what + " at byte " +
                                               std::to_string(pos_) + " of '" + excerpt(s_) + "'");
  }
  Error field(const char* name, const std::string& what) const {
    return make_error(Status::kParseError, path_ + ": " + name + ": " + what);
  }
  void skip_ws() {
    while (pos_ < s_.size() &&
           (s_[pos_] == ' ' || s_[pos_] == '\t' || s_[pos_] == '\n' || s_[pos_] == '\r')) {
      ++pos_;
    }
  }
  bool eat(char c) {
    if (pos_ < s_.size() && s_[pos_] == c) {
      ++pos_;
      return true;
    }
    return false;
  }
  bool starts(std::string_view w) const { return s_.substr(pos_).starts_with(w); }
  bool parse_string(std::string* out) {
    if (pos_ >= s_.size() || (s_[pos_] != '\'' && s_[pos_] != '"')) return false;
    const char q = s_[pos_++];
    const std::size_t close = s_.find(q, pos_);
    if (close == std::string_view::npos) return false;
    *out = std::string(s_.substr(pos_, close - pos_));
    pos_ = close + 1;
    return true;
  }
  Result parse_shape(std::vector<std::int64_t>* shape) {
    shape->clear();
    if (!eat('(')) {
      return field("shape",
                   "expected a tuple such as (2, 3), got '" + excerpt(s_.substr(pos_, 16)) + "'");
    }
    for (;;) {
      skip_ws();
      if (eat(')')) return {};
      if (pos_ >= s_.size() || s_[pos_] < '0' || s_[pos_] > '9') {
        return field("shape", "expected a non-negative integer at byte " + std::to_string(pos_) +
                                  ", got '" + excerpt(s_.substr(pos_, 16)) + "'");
      }
      std::uint64_t v = 0;
      while (pos_ < s_.size() && s_[pos_] >= '0' && s_[pos_] <= '9') {
        if (__builtin_mul_overflow(v, 10u, &v) ||
            __builtin_add_overflow(v, static_cast<unsigned>(s_[pos_] - '0'), &v) ||
            v > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
          return make_error(Status::kOutOfRange, path_ + ": shape: dimension " +
                                                     std::to_string(shape->size()) +
                                                     " is larger than 2^63 - 1");
        }
        ++pos_;
      }
      eat('L');  // Python 2 long suffix, written by old numpy
      shape->push_back(static_cast<std::int64_t>(v));
      skip_ws();
      if (eat(',')) continue;
      skip_ws();
      if (eat(')')) return {};
      return field("shape", "expected ',' or ')' at byte " + std::to_string(pos_) + " of '" +
                                excerpt(s_) + "'");
    }
  }

  const std::string& path_;
  std::string_view s_;
  std::size_t pos_ = 0;
};

}  // namespace

Result write_npy_f32(const std::string& path, std::span<const std::int64_t> shape,
                     const float* data) {
  std::uint64_t numel = 1;
  for (const std::int64_t d : shape) {
    if (d < 0 || __builtin_mul_overflow(numel, static_cast<std::uint64_t>(d), &numel)) {
      return make_error(Status::kInvalidArgument,
                        path + ": shape: invalid shape " + shape_to_string(shape));
    }
  }
  std::uint64_t nbytes = 0;
  if (__builtin_mul_overflow(numel, sizeof(float), &nbytes)) {
    return make_error(Status::kInvalidArgument,
                      path + ": shape: " + shape_to_string(shape) + " is too large");
  }
  if (nbytes > 0 && data == nullptr) {
    return make_error(Status::kInvalidArgument, path + ": data is null");
  }
  std::string dict = "{'descr': '<f4', 'fortran_order': False, 'shape': (";
  for (std::size_t i = 0; i < shape.size(); ++i) {
    if (i) dict += ", ";
    dict += std::to_string(shape[i]);
  }
  if (shape.size() == 1) dict += ",";
  dict += "), }";
  // Pad with spaces and a final newline so that preamble + header is a multiple of 64.
  constexpr std::size_t kPreamble = kMagicBytes + 2 + 2;
  const std::size_t total = (kPreamble + dict.size() + 1 + 63) / 64 * 64;
  const std::size_t header_len = total - kPreamble;
  if (header_len > 0xffff) {
    return make_error(Status::kInvalidArgument,
                      path + ": shape: header for " + std::to_string(shape.size()) +
                          " dimensions does not fit a version 1.0 header");
  }
  dict.append(header_len - dict.size() - 1, ' ');
  dict += '\n';

  unsigned char preamble[kPreamble];
  std::memcpy(preamble, kMagic, kMagicBytes);
  preamble[6] = 1;  // version 1.0
  preamble[7] = 0;
  preamble[8] = static_cast<unsigned char>(header_len & 0xff);
  preamble[9] = static_cast<unsigned char>(header_len >> 8);

  detail::AtomicFileWriter out;
  if (Result r = out.open(path); !r) return r;
  if (Result r = out.write(preamble, sizeof(preamble)); !r) return r;
  if (Result r = out.write(dict.data(), dict.size()); !r) return r;
  if (nbytes > 0) {
    if (Result r = out.write(data, static_cast<std::size_t>(nbytes)); !r) return r;
  }
  return out.commit();
}

Expected<NpyArray> read_npy_f32(const std::string& path) {
  detail::FileDescriptor fd;
  std::uint64_t size = 0;
  if (Result r = detail::open_regular_file(path, &fd, &size); !r) return r.error();

  unsigned char pre[12] = {};
  if (size < 10) {
    return make_error(Status::kOutOfRange, path + ": file is " + std::to_string(size) +
                                               " bytes, shorter than the 10-byte npy preamble");
  }
  if (Result r = detail::pread_exact(fd.get(), path, pre, 10, 0); !r) return r.error();
  if (std::memcmp(pre, kMagic, kMagicBytes) != 0) {
    return make_error(Status::kParseError, path +
                                               ": magic: expected 93 4e 55 4d 50 59 (\\x93NUMPY)"
                                               ", got " +
                                               hex_bytes(pre, kMagicBytes));
  }
  const unsigned major = pre[6], minor = pre[7];
  std::uint64_t header_len = 0;
  std::uint64_t header_start = 0;
  if (major == 1) {
    header_len = pre[8] | (static_cast<std::uint64_t>(pre[9]) << 8);
    header_start = 10;
  } else if (major == 2) {
    if (size < 12) {
      return make_error(Status::kOutOfRange, path + ": file is " + std::to_string(size) +
                                                 " bytes, shorter than the 12-byte npy 2.0 "
                                                 "preamble");
    }
    if (Result r = detail::pread_exact(fd.get(), path, pre + 10, 2, 10); !r) return r.error();
    header_len = pre[8] | (static_cast<std::uint64_t>(pre[9]) << 8) |
                 (static_cast<std::uint64_t>(pre[10]) << 16) |
                 (static_cast<std::uint64_t>(pre[11]) << 24);
    header_start = 12;
  } else {
    return make_error(Status::kUnsupported, path + ": version: expected 1.0 or 2.0, got " +
                                                std::to_string(major) + "." +
                                                std::to_string(minor));
  }
  if (header_len > size - header_start) {
    return make_error(Status::kOutOfRange, path + ": header length " + std::to_string(header_len) +
                                               " runs past the end of the file (" +
                                               std::to_string(size) + " bytes)");
  }
  std::string header(static_cast<std::size_t>(header_len), '\0');
  if (Result r = detail::pread_exact(fd.get(), path, header.data(), header.size(), header_start);
      !r) {
    return r.error();
  }

  std::string descr;
  bool fortran_order = false;
  NpyArray arr;
  if (Result r = HeaderParser(path, header).parse(&descr, &fortran_order, &arr.shape); !r) {
    return r.error();
  }
  std::size_t itemsize = 0;
  if (descr == "<f4") {
    itemsize = 4;
  } else if (descr == "<f8") {
    itemsize = 8;
  } else {
    return make_error(Status::kDTypeMismatch,
                      path + ": descr: expected '<f4' or '<f8', got '" + excerpt(descr) + "'");
  }
  if (fortran_order) {
    return make_error(Status::kUnsupported,
                      path + ": fortran_order: expected False (C order), got True");
  }
  std::uint64_t numel = 1;
  std::uint64_t nbytes = 0;
  bool overflow = false;
  for (const std::int64_t d : arr.shape) {
    overflow = overflow || __builtin_mul_overflow(numel, static_cast<std::uint64_t>(d), &numel);
  }
  overflow = overflow || __builtin_mul_overflow(numel, itemsize, &nbytes);
  if (overflow) {
    return make_error(Status::kOutOfRange,
                      path + ": shape: " + shape_to_string(arr.shape) + " overflows 64 bits");
  }
  const std::uint64_t data_start = header_start + header_len;
  const std::uint64_t available = size - data_start;
  if (available < nbytes) {
    return make_error(Status::kOutOfRange, path + ": truncated data: shape " +
                                               shape_to_string(arr.shape) + " " + descr +
                                               " needs " + std::to_string(nbytes) + " bytes, got " +
                                               std::to_string(available));
  }
  if (available > nbytes) {
    return make_error(Status::kParseError, path + ": " + std::to_string(available - nbytes) +
                                               " trailing bytes after the data (shape " +
                                               shape_to_string(arr.shape) + " " + descr +
                                               " needs " + std::to_string(nbytes) + ")");
  }
  arr.data.resize(static_cast<std::size_t>(numel));
  if (itemsize == 4) {
    if (Result r = detail::pread_exact(fd.get(), path, arr.data.data(),
                                       static_cast<std::size_t>(nbytes), data_start);
        !r) {
      return r.error();
    }
  } else {
    constexpr std::size_t kChunk = 8192;
    double buf[kChunk];
    for (std::size_t i = 0; i < arr.data.size(); i += kChunk) {
      const std::size_t m = std::min(kChunk, arr.data.size() - i);
      if (Result r = detail::pread_exact(fd.get(), path, buf, m * sizeof(double),
                                         data_start + i * sizeof(double));
          !r) {
        return r.error();
      }
      for (std::size_t k = 0; k < m; ++k) arr.data[i + k] = static_cast<float>(buf[k]);
    }
  }
  return arr;
}

}  // namespace anomnovic::runtime
