// Tests for the .npy reader and writer: round trips, the exact header layout numpy writes,
// hand-built 1.0 / 2.0 files with '<f4' and '<f8', and malformed files (each gives a Status
// and a message naming the field with expected vs got).
#include <gtest/gtest.h>
#include <stdlib.h>

#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <iterator>
#include <random>
#include <string>
#include <vector>

#include "anomnovic/runtime/npy.hpp"

namespace anomnovic::runtime {
namespace {

namespace fs = std::filesystem;

#define EXPECT_HAS(message, part)                    \
  EXPECT_NE((message).find(part), std::string::npos) \
      << "missing '" << (part) << "' in: " << (message)

template <class T>
std::string raw_bytes(const std::vector<T>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
}

// A .npy image with the given version and header text (not padded unless the caller pads).
std::string npy_image(int major, const std::string& header, const std::string& data) {
  std::string s = std::string("\x93NUMPY", 6);
  s += static_cast<char>(major);
  s += '\0';
  const std::size_t n = header.size();
  s += static_cast<char>(n & 0xff);
  s += static_cast<char>((n >> 8) & 0xff);
  if (major >= 2) {
    s += static_cast<char>((n >> 16) & 0xff);
    s += static_cast<char>((n >> 24) & 0xff);
  }
  return s + header + data;
}

class NpyTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string templ = (fs::path(::testing::TempDir()) / "anomnovic_npy_XXXXXX").string();
    ASSERT_NE(::mkdtemp(templ.data()), nullptr);
    dir_ = templ;
  }
  void TearDown() override {
    std::error_code ec;
    fs::remove_all(dir_, ec);
  }
  std::string path(const std::string& name) const { return (dir_ / name).string(); }
  std::string write(const std::string& name, const std::string& bytes) const {
    const std::string p = path(name);
    std::ofstream f(p, std::ios::binary | std::ios::trunc);
    f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    f.close();
    EXPECT_TRUE(f.good()) << p;
    return p;
  }
  std::string read(const std::string& p) const {
    std::ifstream f(p, std::ios::binary);
    return std::string(std::istreambuf_iterator<char>(f), {});
  }
  Error read_error(const std::string& bytes, Status code) {
    const std::string p = write("bad.npy", bytes);
    auto arr = read_npy_f32(p);
    EXPECT_FALSE(arr);
    if (arr) return {};
    EXPECT_EQ(arr.error().code, code) << to_string(arr.error().code) << ": " << arr.error().message;
    EXPECT_HAS(arr.error().message, p);
    return arr.error();
  }
  // A valid '<f4' dict with the given overrides spliced in.
  static std::string dict(const std::string& descr = "'<f4'", const std::string& fortran = "False",
                          const std::string& shape = "(2, 3)") {
    return "{'descr': " + descr + ", 'fortran_order': " + fortran + ", 'shape': " + shape + ", }\n";
  }
  fs::path dir_;
};

TEST_F(NpyTest, RoundTripManyShapes) {
  const std::uint32_t seed = 7;
  std::cout << "[ seed     ] " << seed << "\n";
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> dist(-10.0f, 10.0f);
  const std::vector<std::vector<std::int64_t>> shapes = {
      {2, 3}, {5}, {}, {0, 3}, {2, 1, 4}, {1, 197, 768}, {3, 2, 2, 2, 2}};
  for (const auto& shape : shapes) {
    std::int64_t numel = 1;
    for (auto d : shape) numel *= d;
    std::vector<float> data(static_cast<std::size_t>(numel));
    for (float& v : data) v = dist(rng);
    const std::string p = path("rt.npy");
    ASSERT_TRUE(write_npy_f32(p, shape, data.data()));
    EXPECT_FALSE(fs::exists(p + ".tmp"));
    auto arr = read_npy_f32(p);
    ASSERT_TRUE(arr) << arr.error().message;
    EXPECT_EQ(arr->shape, shape);
    ASSERT_EQ(arr->data.size(), data.size());
    for (std::size_t i = 0; i < data.size(); ++i) {
      ASSERT_EQ(std::bit_cast<std::uint32_t>(arr->data[i]), std::bit_cast<std::uint32_t>(data[i]));
    }
  }
}

TEST_F(NpyTest, WriterHeaderMatchesNumpyLayout) {
  const std::vector<float> data = {1, 2, 3, 4, 5, 6};
  const std::int64_t shape[] = {2, 3};
  ASSERT_TRUE(write_npy_f32(path("a.npy"), shape, data.data()));
  const std::string got = read(path("a.npy"));
  // numpy.save(np.arange(1, 7, dtype='<f4').reshape(2, 3)) writes exactly this (format 1.0,
  // preamble + header padded to 128 bytes, the next multiple of 64).
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
  header.append(128 - 10 - header.size() - 1, ' ');
  header += '\n';
  EXPECT_EQ(got, npy_image(1, header, raw_bytes(data)));
  EXPECT_EQ(10 + header.size(), 128u);

  const std::int64_t shape1[] = {6};
  ASSERT_TRUE(write_npy_f32(path("b.npy"), shape1, data.data()));
  EXPECT_HAS(read(path("b.npy")), "'shape': (6,), }");
  ASSERT_TRUE(write_npy_f32(path("c.npy"), {}, data.data()));
  EXPECT_HAS(read(path("c.npy")), "'shape': (), }");
}

TEST_F(NpyTest, ReadsHandBuiltF8Version1WithOtherSpelling) {
  // Double quotes, different key order, no trailing comma, no 64-byte padding.
  const std::vector<double> data = {0.5, -1.25, 1e300, 3.0};
  const std::string p = write(
      "f8.npy", npy_image(1, "{\"shape\": (4,), \"fortran_order\": False, \"descr\": \"<f8\"}\n",
                          raw_bytes(data)));
  auto arr = read_npy_f32(p);
  ASSERT_TRUE(arr) << arr.error().message;
  EXPECT_EQ(arr->shape, (std::vector<std::int64_t>{4}));
  ASSERT_EQ(arr->data.size(), 4u);
  EXPECT_EQ(arr->data[0], 0.5f);
  EXPECT_EQ(arr->data[1], -1.25f);
  EXPECT_TRUE(std::isinf(arr->data[2]));  // out of f32 range: rounds to inf, as a cast does
  EXPECT_EQ(arr->data[3], 3.0f);
}

TEST_F(NpyTest, ReadsVersion2AndPython2Longs) {
  const std::vector<float> data = {1, 2, 3, 4, 5, 6};
  auto arr = read_npy_f32(
      write("v2.npy", npy_image(2, dict("'<f4'", "False", "(3L, 2L)"), raw_bytes(data))));
  ASSERT_TRUE(arr) << arr.error().message;
  EXPECT_EQ(arr->shape, (std::vector<std::int64_t>{3, 2}));
  EXPECT_EQ(arr->data, data);
}

TEST_F(NpyTest, ReadsLargeF8InChunks) {
  std::vector<double> data(20000);
  for (std::size_t i = 0; i < data.size(); ++i) data[i] = static_cast<double>(i) * 0.5;
  auto arr = read_npy_f32(
      write("big.npy", npy_image(1, dict("'<f8'", "False", "(20000,)"), raw_bytes(data))));
  ASSERT_TRUE(arr) << arr.error().message;
  ASSERT_EQ(arr->data.size(), data.size());
  for (std::size_t i = 0; i < data.size(); ++i)
    ASSERT_EQ(arr->data[i], static_cast<float>(data[i]));
}

TEST_F(NpyTest, MissingFile) {
  auto arr = read_npy_f32(path("absent.npy"));
  ASSERT_FALSE(arr);
  EXPECT_EQ(arr.error().code, Status::kNotFound);
  EXPECT_HAS(arr.error().message, "absent.npy");
}

TEST_F(NpyTest, BadMagic) {
  Error e = read_error("PK\x03\x04 not npy at all", Status::kParseError);
  EXPECT_HAS(e.message, "magic: expected 93 4e 55 4d 50 59");
  EXPECT_HAS(e.message, "got 50 4b 03 04 20 6e");
}

TEST_F(NpyTest, ShorterThanPreamble) {
  Error e = read_error(std::string("\x93NUM", 4), Status::kOutOfRange);
  EXPECT_HAS(e.message, "file is 4 bytes, shorter than the 10-byte npy preamble");
}

TEST_F(NpyTest, UnsupportedVersion) {
  Error e = read_error(npy_image(3, dict(), std::string(24, '\0')), Status::kUnsupported);
  EXPECT_HAS(e.message, "version: expected 1.0 or 2.0, got 3.0");
}

TEST_F(NpyTest, HeaderLengthPastEnd) {
  std::string bytes = npy_image(1, dict(), "");
  bytes.resize(20);
  Error e = read_error(bytes, Status::kOutOfRange);
  EXPECT_HAS(e.message, "header length");
  EXPECT_HAS(e.message, "runs past the end of the file (20 bytes)");
}

TEST_F(NpyTest, WrongDescr) {
  Error e = read_error(npy_image(1, dict("'>f4'"), std::string(24, '\0')), Status::kDTypeMismatch);
  EXPECT_HAS(e.message, "descr: expected '<f4' or '<f8', got '>f4'");
  e = read_error(npy_image(1, dict("'<i8'"), std::string(48, '\0')), Status::kDTypeMismatch);
  EXPECT_HAS(e.message, "got '<i8'");
  e = read_error(npy_image(1, dict("4"), std::string(24, '\0')), Status::kParseError);
  EXPECT_HAS(e.message, "descr: expected a quoted string");
}

TEST_F(NpyTest, FortranOrder) {
  Error e =
      read_error(npy_image(1, dict("'<f4'", "True"), std::string(24, '\0')), Status::kUnsupported);
  EXPECT_HAS(e.message, "fortran_order: expected False (C order), got True");
  e = read_error(npy_image(1, dict("'<f4'", "0"), std::string(24, '\0')), Status::kParseError);
  EXPECT_HAS(e.message, "fortran_order: expected True or False, got '0");
}

TEST_F(NpyTest, BadShape) {
  Error e = read_error(npy_image(1, dict("'<f4'", "False", "(2, -3)"), ""), Status::kParseError);
  EXPECT_HAS(e.message, "shape: expected a non-negative integer");
  EXPECT_HAS(e.message, "got '-3)");
  e = read_error(npy_image(1, dict("'<f4'", "False", "[2, 3]"), ""), Status::kParseError);
  EXPECT_HAS(e.message, "shape: expected a tuple such as (2, 3), got '[2, 3]");
  e = read_error(npy_image(1, dict("'<f4'", "False", "(2 3)"), ""), Status::kParseError);
  EXPECT_HAS(e.message, "shape: expected ',' or ')'");
  e = read_error(npy_image(1, dict("'<f4'", "False", "(99999999999999999999,)"), ""),
                 Status::kOutOfRange);
  EXPECT_HAS(e.message, "shape: dimension 0 is larger than 2^63 - 1");
  e = read_error(npy_image(1, dict("'<f4'", "False", "(4294967296, 4294967296)"), ""),
                 Status::kOutOfRange);
  EXPECT_HAS(e.message, "shape: [4294967296, 4294967296] overflows 64 bits");
}

TEST_F(NpyTest, MissingAndUnexpectedKeys) {
  Error e = read_error(npy_image(1, "{'descr': '<f4', 'shape': (1,)}", std::string(4, '\0')),
                       Status::kNotFound);
  EXPECT_HAS(e.message, "header: missing key 'fortran_order'");
  e = read_error(npy_image(1, "{'descr': '<f4', 'fortran_order': False, 'shape': (1,), 'x': 1}",
                           std::string(4, '\0')),
                 Status::kUnexpected);
  EXPECT_HAS(e.message, "header: unexpected key 'x'");
  e = read_error(npy_image(1, "{'descr': '<f4', 'descr': '<f4', 'fortran_order': False}", ""),
                 Status::kParseError);
  EXPECT_HAS(e.message, "duplicate key 'descr'");
}

TEST_F(NpyTest, MalformedDict) {
  Error e = read_error(npy_image(1, "'descr': '<f4'", ""), Status::kParseError);
  EXPECT_HAS(e.message, "header: expected '{' at the start");
  e = read_error(npy_image(1, "{'descr' '<f4'}", ""), Status::kParseError);
  EXPECT_HAS(e.message, "expected ':' after key 'descr'");
  e = read_error(npy_image(1, dict() + "junk", std::string(24, '\0')), Status::kParseError);
  EXPECT_HAS(e.message, "unexpected text after the header dict");
  e = read_error(npy_image(1, "{'descr': '<f4", ""), Status::kParseError);
  EXPECT_HAS(e.message, "descr: expected a quoted string");
}

TEST_F(NpyTest, TruncatedDataAndTrailingBytes) {
  Error e = read_error(npy_image(1, dict(), std::string(20, '\0')), Status::kOutOfRange);
  EXPECT_HAS(e.message, "truncated data: shape [2, 3] <f4 needs 24 bytes, got 20");
  e = read_error(npy_image(1, dict("'<f8'"), std::string(47, '\0')), Status::kOutOfRange);
  EXPECT_HAS(e.message, "needs 48 bytes, got 47");
  e = read_error(npy_image(1, dict(), std::string(28, '\0')), Status::kParseError);
  EXPECT_HAS(e.message, "4 trailing bytes after the data");
}

TEST_F(NpyTest, RandomHeaderCorruptionNeverCrashes) {
  const std::vector<float> data(6, 1.0f);
  const std::int64_t shape[] = {2, 3};
  ASSERT_TRUE(write_npy_f32(path("v.npy"), shape, data.data()));
  const std::string valid = read(path("v.npy"));
  const std::uint32_t seed = 99;
  std::cout << "[ seed     ] " << seed << "\n";
  std::mt19937 rng(seed);
  int rejected = 0;
  for (int iter = 0; iter < 300; ++iter) {
    std::string bytes = valid;
    const int edits = 1 + static_cast<int>(rng() % 3);
    for (int k = 0; k < edits; ++k) bytes[rng() % 64] = static_cast<char>(rng());
    auto arr = read_npy_f32(write("fuzz.npy", bytes));
    if (!arr) {
      ++rejected;
      EXPECT_FALSE(arr.error().message.empty());
    } else {
      std::size_t numel = 1;
      for (auto d : arr->shape) numel *= static_cast<std::size_t>(d);
      EXPECT_EQ(arr->data.size(), numel);
    }
  }
  EXPECT_GT(rejected, 100);
}

TEST_F(NpyTest, WriterFailsCleanly) {
  const float v[1] = {1.0f};
  const std::string missing_dir = path("no/dir/x.npy");
  const std::int64_t shape[] = {1};
  Result r = write_npy_f32(missing_dir, shape, v);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kIoError);
  EXPECT_HAS(r.error().message, missing_dir);

  const std::int64_t negative[] = {2, -1};
  r = write_npy_f32(path("x.npy"), negative, v);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kInvalidArgument);
  EXPECT_HAS(r.error().message, "shape: invalid shape [2, -1]");
  r = write_npy_f32(path("x.npy"), shape, nullptr);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kInvalidArgument);
  EXPECT_FALSE(fs::exists(path("x.npy")));
  EXPECT_FALSE(fs::exists(path("x.npy.tmp")));
}

}  // namespace
}  // namespace anomnovic::runtime
