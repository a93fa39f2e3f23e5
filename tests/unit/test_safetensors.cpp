// Tests for the safetensors reader, checker and writer. The reader is tested against files
// built byte by byte (u64 little-endian header length + JSON + data), not only against our
// own writer, and against a catalogue of malformed files: each must give a distinct Status
// and a message naming the tensor and expected vs got, never a crash.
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

#include "anomnovic/runtime/safetensors.hpp"

namespace anomnovic::runtime {
namespace {

namespace fs = std::filesystem;

std::string u64_le(std::uint64_t v) {
  std::string s(8, '\0');
  for (int i = 0; i < 8; ++i) s[i] = static_cast<char>((v >> (8 * i)) & 0xff);
  return s;
}

// A safetensors file image: u64 LE header length, header, data.
std::string file_image(const std::string& header, const std::string& data = "") {
  return u64_le(header.size()) + header + data;
}

template <class T>
std::string raw_bytes(const std::vector<T>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
}

std::uint32_t float_bits(float f) { return std::bit_cast<std::uint32_t>(f); }

class SafeTensorsTest : public ::testing::Test {
 protected:
  void SetUp() override {
    std::string templ = (fs::path(::testing::TempDir()) / "anomnovic_st_XXXXXX").string();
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
  // Opens a file built from header + data and expects an Error with the code; returns it.
  Error open_error(const std::string& header, const std::string& data, Status code) {
    const std::string p = write("bad.safetensors", file_image(header, data));
    auto st = SafeTensors::open(p);
    EXPECT_FALSE(st) << "opened: " << header;
    if (st) return {};
    EXPECT_EQ(st.error().code, code) << to_string(st.error().code) << ": " << st.error().message;
    EXPECT_NE(st.error().message.find(p), std::string::npos) << st.error().message;
    return st.error();
  }
  fs::path dir_;
};

#define EXPECT_HAS(message, part)                    \
  EXPECT_NE((message).find(part), std::string::npos) \
      << "missing '" << (part) << "' in: " << (message)

// ---------------------------------------------------------------------------------------------
// Round trip and format layout.

TEST_F(SafeTensorsTest, RoundTripF32F16BF16AndMetadata) {
  const std::vector<float> a = {1.0f, -2.5f, 3.25f, 0.0f, -0.0f, 1e-30f};
  // F16 bits: 1.5, -2, 65504 (max), 2^-14 (min normal), 2^-24 (min subnormal), +inf.
  const std::vector<std::uint16_t> b = {0x3e00, 0xc000, 0x7bff, 0x0400, 0x0001, 0x7c00};
  // BF16 bits: 1, -3, 2^-126 (min normal), -inf.
  const std::vector<std::uint16_t> c = {0x3f80, 0xc040, 0x0080, 0xff80};
  const std::vector<TensorWrite> tw = {
      {"a.weight", DType::kF32, {2, 3}, a.data()},
      {"b", DType::kF16, {6}, b.data()},
      {"c", DType::kBF16, {2, 1, 2}, c.data()},
  };
  const std::string p = path("rt.safetensors");
  ASSERT_TRUE(write_safetensors(p, tw, {{"format", "pt"}, {"note", "héllo"}}));
  EXPECT_FALSE(fs::exists(p + ".tmp"));

  auto st = SafeTensors::open(p);
  ASSERT_TRUE(st) << st.error().message;
  EXPECT_EQ(st->path(), p);
  ASSERT_EQ(st->tensors().size(), 3u);
  EXPECT_EQ(st->tensors()[0].name, "a.weight");  // file order
  EXPECT_EQ(st->tensors()[1].name, "b");
  EXPECT_EQ(st->tensors()[2].name, "c");
  EXPECT_EQ(st->metadata().at("format"), "pt");
  EXPECT_EQ(st->metadata().at("note"), "héllo");
  EXPECT_EQ(st->metadata().size(), 2u);

  const TensorInfo* ta = st->find("a.weight");
  ASSERT_NE(ta, nullptr);
  EXPECT_EQ(ta->dtype, DType::kF32);
  EXPECT_EQ(ta->shape, (std::vector<std::int64_t>{2, 3}));
  EXPECT_EQ(ta->numel(), 6);
  EXPECT_EQ(ta->begin, 0u);
  EXPECT_EQ(ta->end, 24u);
  EXPECT_EQ(st->bytes(*ta).size(), 24u);
  EXPECT_EQ(std::memcmp(st->bytes(*ta).data(), a.data(), 24), 0);
  EXPECT_EQ(st->find("nope"), nullptr);

  std::vector<float> out(6, 99.0f);
  ASSERT_TRUE(st->read_f32(*ta, out.data()));
  for (int i = 0; i < 6; ++i) EXPECT_EQ(float_bits(out[i]), float_bits(a[i])) << i;

  const std::int64_t b_shape[] = {6};
  ASSERT_TRUE(st->read_f32("b", b_shape, out.data()));
  EXPECT_EQ(out[0], 1.5f);
  EXPECT_EQ(out[1], -2.0f);
  EXPECT_EQ(out[2], 65504.0f);
  EXPECT_EQ(out[3], std::ldexp(1.0f, -14));
  EXPECT_EQ(out[4], std::ldexp(1.0f, -24));
  EXPECT_TRUE(std::isinf(out[5]) && out[5] > 0);

  const std::int64_t c_shape[] = {2, 1, 2};
  ASSERT_TRUE(st->read_f32("c", c_shape, out.data()));
  EXPECT_EQ(out[0], 1.0f);
  EXPECT_EQ(out[1], -3.0f);
  EXPECT_EQ(out[2], std::ldexp(1.0f, -126));
  EXPECT_TRUE(std::isinf(out[3]) && out[3] < 0);
}

TEST_F(SafeTensorsTest, WriterLayoutMatchesTheFormatByteForByte) {
  const std::vector<float> a = {1.0f, 2.0f};
  const std::vector<std::uint16_t> b = {0x3c00, 0x4000, 0x4200};
  const std::vector<TensorWrite> tw = {{"z", DType::kF32, {2}, a.data()},
                                       {"a", DType::kF16, {3, 1}, b.data()}};
  const std::string p = path("layout.safetensors");
  ASSERT_TRUE(write_safetensors(p, tw, {{"k", "v"}}));

  // Keys in the given order (not sorted), __metadata__ first, compact JSON, space padded to 8.
  std::string json =
      R"({"__metadata__":{"k":"v"},"z":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
      R"("a":{"dtype":"F16","shape":[3,1],"data_offsets":[8,14]}})";
  json.append((8 - json.size() % 8) % 8, ' ');
  const std::string expected = file_image(json, raw_bytes(a) + raw_bytes(b));
  const std::string got = read(p);
  EXPECT_EQ(got.size() % 2, 0u);
  EXPECT_EQ(json.size() % 8, 0u);
  EXPECT_EQ(got, expected);
}

TEST_F(SafeTensorsTest, ReadsHandBuiltFileWithUnalignedDataAndShuffledEntries) {
  // Odd header length, so the data section starts at an odd byte: every float is unaligned.
  // Entries list fields in a different order, tensors are not in offset order, and there is
  // whitespace and a gap of 2 bytes between tensors.
  const std::vector<float> second = {7.0f, -8.5f};
  const std::vector<float> first = {0.5f};
  std::string header = R"( { "y" : {"data_offsets":[6,14], "shape":[2], "dtype":"F32"},)"
                       R"( "x":{"shape":[],"dtype":"F32","data_offsets":[0,4]}})";
  if (header.size() % 2 == 0) header += ' ';
  ASSERT_EQ((8 + header.size()) % 2, 1u);
  const std::string data = raw_bytes(first) + std::string("\xAA\xBB", 2) + raw_bytes(second);
  const std::string p = write("hand.safetensors", file_image(header, data));

  auto st = SafeTensors::open(p);
  ASSERT_TRUE(st) << st.error().message;
  ASSERT_EQ(st->tensors().size(), 2u);
  EXPECT_EQ(st->tensors()[0].name, "y");
  EXPECT_EQ(st->tensors()[1].name, "x");
  EXPECT_TRUE(st->metadata().empty());
  const TensorInfo* x = st->find("x");
  ASSERT_NE(x, nullptr);
  EXPECT_TRUE(x->shape.empty());
  EXPECT_EQ(x->numel(), 1);  // scalar
  float v = 0;
  ASSERT_TRUE(st->read_f32(*x, &v));
  EXPECT_EQ(v, 0.5f);
  float w[2] = {};
  const std::int64_t shape[] = {2};
  ASSERT_TRUE(st->read_f32("y", shape, w));
  EXPECT_EQ(w[0], 7.0f);
  EXPECT_EQ(w[1], -8.5f);
}

TEST_F(SafeTensorsTest, ZeroElementTensorsAndEmptyDataSection) {
  const std::string p =
      write("empty.safetensors",
            file_image(R"({"e":{"dtype":"F32","shape":[0,768],"data_offsets":[0,0]},)"
                       R"("f":{"dtype":"BF16","shape":[3,0],"data_offsets":[0,0]}})"));
  auto st = SafeTensors::open(p);
  ASSERT_TRUE(st) << st.error().message;
  ASSERT_EQ(st->tensors().size(), 2u);
  EXPECT_EQ(st->tensors()[0].numel(), 0);
  EXPECT_TRUE(st->bytes(st->tensors()[0]).empty());
  EXPECT_TRUE(st->read_f32(st->tensors()[0], nullptr));  // nothing to write
  EXPECT_TRUE(st->read_f32(st->tensors()[1], nullptr));

  // The writer produces the same kind of file.
  const std::vector<TensorWrite> tw = {{"e", DType::kF32, {0, 4}, nullptr}};
  ASSERT_TRUE(write_safetensors(path("empty2.safetensors"), tw));
  auto st2 = SafeTensors::open(path("empty2.safetensors"));
  ASSERT_TRUE(st2) << st2.error().message;
  EXPECT_EQ(st2->tensors()[0].shape, (std::vector<std::int64_t>{0, 4}));

  // No tensors at all.
  ASSERT_TRUE(write_safetensors(path("none.safetensors"), {}));
  auto st3 = SafeTensors::open(path("none.safetensors"));
  ASSERT_TRUE(st3) << st3.error().message;
  EXPECT_TRUE(st3->tensors().empty());
}

// Reference: value of a binary16 bit pattern computed in double from the definition.
TEST_F(SafeTensorsTest, F16ConversionIsExactForAll65536BitPatterns) {
  std::vector<std::uint16_t> all(65536);
  for (std::uint32_t i = 0; i < 65536; ++i) all[i] = static_cast<std::uint16_t>(i);
  const std::vector<TensorWrite> tw = {{"h", DType::kF16, {256, 256}, all.data()}};
  ASSERT_TRUE(write_safetensors(path("f16.safetensors"), tw));
  auto st = SafeTensors::open(path("f16.safetensors"));
  ASSERT_TRUE(st) << st.error().message;
  std::vector<float> out(65536);
  ASSERT_TRUE(st->read_f32(st->tensors()[0], out.data()));
  int mismatches = 0;
  for (std::uint32_t h = 0; h < 65536; ++h) {
    const bool neg = (h & 0x8000) != 0;
    const int exp = static_cast<int>((h >> 10) & 0x1f);
    const int mant = static_cast<int>(h & 0x3ff);
    std::uint32_t want;
    if (exp == 31) {  // inf / NaN: exponent all ones, payload shifted into the top bits
      want = (neg ? 0x80000000u : 0u) | 0x7f800000u | (static_cast<std::uint32_t>(mant) << 13);
    } else {
      const double mag = exp == 0 ? std::ldexp(static_cast<double>(mant), -24)
                                  : std::ldexp(1.0 + mant / 1024.0, exp - 15);
      want = float_bits(static_cast<float>(neg ? -mag : mag));
    }
    if (float_bits(out[h]) != want && ++mismatches <= 5) {
      ADD_FAILURE() << "f16 0x" << std::hex << h << ": got bits 0x" << float_bits(out[h])
                    << ", want 0x" << want;
    }
  }
  EXPECT_EQ(mismatches, 0);
}

TEST_F(SafeTensorsTest, BF16ConversionIsAShiftForEveryBitPattern) {
  std::vector<std::uint16_t> all(65536);
  for (std::uint32_t i = 0; i < 65536; ++i) all[i] = static_cast<std::uint16_t>(i);
  const std::vector<TensorWrite> tw = {{"h", DType::kBF16, {65536}, all.data()}};
  ASSERT_TRUE(write_safetensors(path("bf16.safetensors"), tw));
  auto st = SafeTensors::open(path("bf16.safetensors"));
  ASSERT_TRUE(st) << st.error().message;
  std::vector<float> out(65536);
  ASSERT_TRUE(st->read_f32(st->tensors()[0], out.data()));
  int mismatches = 0;
  for (std::uint32_t h = 0; h < 65536; ++h) mismatches += float_bits(out[h]) != (h << 16);
  EXPECT_EQ(mismatches, 0);
}

TEST_F(SafeTensorsTest, MoveTransfersTheMapping) {
  const std::vector<float> a = {4.0f, 5.0f};
  const std::vector<TensorWrite> tw = {{"a", DType::kF32, {2}, a.data()}};
  ASSERT_TRUE(write_safetensors(path("m.safetensors"), tw));
  ASSERT_TRUE(write_safetensors(path("n.safetensors"), {}));
  auto opened = SafeTensors::open(path("m.safetensors"));
  ASSERT_TRUE(opened);
  SafeTensors sut = std::move(*opened);
  EXPECT_TRUE(opened->tensors().empty());
  EXPECT_TRUE(opened->bytes(sut.tensors()[0]).empty());  // moved-from holds no mapping
  float out[2] = {};
  ASSERT_TRUE(sut.read_f32(sut.tensors()[0], out));
  EXPECT_EQ(out[1], 5.0f);

  auto other = SafeTensors::open(path("n.safetensors"));
  ASSERT_TRUE(other);
  *other = std::move(sut);  // unmaps n, takes m
  ASSERT_EQ(other->tensors().size(), 1u);
  ASSERT_TRUE(other->read_f32(other->tensors()[0], out));
  EXPECT_EQ(out[0], 4.0f);
  EXPECT_EQ(other->path(), path("m.safetensors"));
}

// ---------------------------------------------------------------------------------------------
// Malformed files: one test per failure, asserting the code and the key parts of the message.

TEST_F(SafeTensorsTest, MissingFileIsNotFound) {
  auto st = SafeTensors::open(path("absent.safetensors"));
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().code, Status::kNotFound);
  EXPECT_HAS(st.error().message, "absent.safetensors");
}

TEST_F(SafeTensorsTest, DirectoryIsAnIoError) {
  auto st = SafeTensors::open(dir_.string());
  ASSERT_FALSE(st);
  EXPECT_EQ(st.error().code, Status::kIoError);
  EXPECT_HAS(st.error().message, "not a regular file");
}

TEST_F(SafeTensorsTest, TruncatedFileFailsAtEveryCutPoint) {
  const std::vector<float> a(10, 1.0f), b(6, 2.0f);
  const std::vector<TensorWrite> tw = {{"first", DType::kF32, {10}, a.data()},
                                       {"last", DType::kF32, {2, 3}, b.data()}};
  ASSERT_TRUE(write_safetensors(path("full.safetensors"), tw));
  const std::string full = read(path("full.safetensors"));
  std::uint64_t n = 0;
  std::memcpy(&n, full.data(), 8);
  ASSERT_EQ(full.size(), 8 + n + 64);

  struct Cut {
    std::size_t size;
    const char* part;
  };
  const Cut cuts[] = {{0, "file is 0 bytes, shorter than the 8-byte header length"},
                      {3, "file is 3 bytes"},
                      {7, "file is 7 bytes"},
                      {8, "runs past the end of the file (8 bytes, so at most 0 header bytes"},
                      {8 + n / 2, "runs past the end of the file"},
                      {8 + n - 1, "runs past the end of the file"},
                      {8 + n + 20,
                       "tensor 'first': data_offsets [0, 40] end past the data section, "
                       "which holds 20 bytes"},
                      {full.size() - 1,
                       "tensor 'last': data_offsets [40, 64] end past the data "
                       "section, which holds 63 bytes"}};
  for (const Cut& cut : cuts) {
    SCOPED_TRACE("cut at " + std::to_string(cut.size));
    const std::string p = write("cut.safetensors", full.substr(0, cut.size));
    auto st = SafeTensors::open(p);
    ASSERT_FALSE(st);
    EXPECT_EQ(st.error().code, Status::kOutOfRange) << st.error().message;
    EXPECT_HAS(st.error().message, cut.part);
    EXPECT_HAS(st.error().message, p);
  }
  // Cut exactly after the header: the data section is empty, the first tensor needs 40.
  const std::string p = write("cut.safetensors", full.substr(0, 8 + n));
  auto st = SafeTensors::open(p);
  ASSERT_FALSE(st);
  EXPECT_HAS(st.error().message, "which holds 0 bytes");
}

TEST_F(SafeTensorsTest, HeaderLengthPastEndOrAbsurd) {
  {
    const std::string p = write("a.safetensors", u64_le(1000) + "{}");
    auto st = SafeTensors::open(p);
    ASSERT_FALSE(st);
    EXPECT_EQ(st.error().code, Status::kOutOfRange);
    EXPECT_HAS(st.error().message, "header length 1000 runs past the end of the file (10 bytes");
  }
  {
    const std::string p = write("b.safetensors", u64_le(~0ull) + "{}");
    auto st = SafeTensors::open(p);
    ASSERT_FALSE(st);
    EXPECT_EQ(st.error().code, Status::kOutOfRange);
    EXPECT_HAS(st.error().message, "header length 18446744073709551615 exceeds the limit");
  }
}

TEST_F(SafeTensorsTest, NonJsonHeader) {
  Error e = open_error("this is not json", "", Status::kParseError);
  EXPECT_HAS(e.message, "is not valid JSON");
  e = open_error(R"({"a": {"dtype": "F32",)", "", Status::kParseError);  // cut JSON
  EXPECT_HAS(e.message, "is not valid JSON");
  e = open_error("{} trailing", "", Status::kParseError);
  EXPECT_HAS(e.message, "is not valid JSON");
  e = open_error(std::string(16, '\0'), "", Status::kParseError);
  EXPECT_HAS(e.message, "is not valid JSON");
  e = open_error("", "", Status::kParseError);  // zero-length header
  EXPECT_HAS(e.message, "header (0 bytes) is not valid JSON");
}

TEST_F(SafeTensorsTest, HeaderNotAnObject) {
  Error e = open_error("[1, 2]", "", Status::kParseError);
  EXPECT_HAS(e.message, "header is array");
  EXPECT_HAS(e.message, "expected a JSON object");
}

TEST_F(SafeTensorsTest, DuplicateKeys) {
  Error e = open_error(R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},)"
                       R"("w":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})",
                       std::string(8, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "duplicate key 'w'");
  e = open_error(R"({"w":{"dtype":"F32","dtype":"F16","shape":[1],"data_offsets":[0,4]}})",
                 std::string(4, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "duplicate key 'dtype'");
}

TEST_F(SafeTensorsTest, DeepNestingIsRejectedWithoutRecursion) {
  const std::string deep = std::string(200000, '[') + std::string(200000, ']');
  Error e = open_error(deep, "", Status::kParseError);
  EXPECT_HAS(e.message, "nests deeper");
  e = open_error(R"({"w":{"dtype":"F32","shape":[[1]],"data_offsets":[0,4]}})",
                 std::string(4, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "nests deeper");
}

TEST_F(SafeTensorsTest, EntryNotAnObject) {
  Error e = open_error(R"({"blocks.0.norm1.weight": [1, 2]})", "", Status::kParseError);
  EXPECT_HAS(e.message, "tensor 'blocks.0.norm1.weight': entry is array");
}

TEST_F(SafeTensorsTest, MissingField) {
  Error e = open_error(R"({"w":{"dtype":"F32","shape":[1]}})", "", Status::kNotFound);
  EXPECT_HAS(e.message, "tensor 'w': missing field 'data_offsets'");
  e = open_error(R"({"w":{"shape":[1],"data_offsets":[0,4]}})", "", Status::kNotFound);
  EXPECT_HAS(e.message, "missing field 'dtype'");
}

TEST_F(SafeTensorsTest, ExtraField) {
  Error e = open_error(R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4],"crc":1}})",
                       std::string(4, '\0'), Status::kUnexpected);
  EXPECT_HAS(e.message, "tensor 'w': unexpected field 'crc'");
}

TEST_F(SafeTensorsTest, DTypeNotAStringUnknownOrForeign) {
  Error e = open_error(R"({"w":{"dtype":32,"shape":[1],"data_offsets":[0,4]}})",
                       std::string(4, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "tensor 'w': dtype is number 32, expected a string");
  e = open_error(R"({"w":{"dtype":"F99","shape":[1],"data_offsets":[0,4]}})", std::string(4, '\0'),
                 Status::kDTypeMismatch);
  EXPECT_HAS(e.message, "tensor 'w': unknown dtype 'F99'");
  e = open_error(R"({"w":{"dtype":"f32","shape":[1],"data_offsets":[0,4]}})", std::string(4, '\0'),
                 Status::kDTypeMismatch);  // case matters
  EXPECT_HAS(e.message, "unknown dtype 'f32'");
  e = open_error(R"({"w":{"dtype":"F8_E4M3","shape":[1],"data_offsets":[0,1]}})",
                 std::string(1, '\0'), Status::kUnsupported);
  EXPECT_HAS(e.message, "tensor 'w': dtype F8_E4M3 is not supported");
}

TEST_F(SafeTensorsTest, ShapeNotAnArrayOfNonNegativeIntegers) {
  Error e = open_error(R"({"w":{"dtype":"F32","shape":4,"data_offsets":[0,16]}})",
                       std::string(16, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "tensor 'w': shape is number 4, expected an array");
  e = open_error(R"({"w":{"dtype":"F32","shape":[2,-1],"data_offsets":[0,8]}})",
                 std::string(8, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "shape dimension 1 is number -1, expected a non-negative integer");
  e = open_error(R"({"w":{"dtype":"F32","shape":[2.0],"data_offsets":[0,8]}})",
                 std::string(8, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "shape dimension 0 is number 2.0");
  e = open_error(R"({"w":{"dtype":"F32","shape":["2"],"data_offsets":[0,8]}})",
                 std::string(8, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "shape dimension 0 is string");
}

TEST_F(SafeTensorsTest, NumelOverflow) {
  // 2^40 * 2^40 = 2^80 elements.
  Error e = open_error(R"({"w":{"dtype":"F32","shape":[1099511627776,1099511627776],)"
                       R"("data_offsets":[0,0]}})",
                       "", Status::kOutOfRange);
  EXPECT_HAS(e.message, "tensor 'w': shape [1099511627776, 1099511627776] F32 needs more than");
  // 2^62 elements fit, but 2^62 * 4 bytes does not.
  e = open_error(R"({"w":{"dtype":"F32","shape":[4611686018427387904],"data_offsets":[0,0]}})", "",
                 Status::kOutOfRange);
  EXPECT_HAS(e.message, "needs more than");
  // A dimension beyond int64.
  e = open_error(R"({"w":{"dtype":"U8","shape":[9223372036854775808],"data_offsets":[0,0]}})", "",
                 Status::kOutOfRange);
  EXPECT_HAS(e.message, "shape dimension 0 is 9223372036854775808");
  // A product that wraps to exactly zero bytes (2^32 * 2^32) must not pass as empty.
  e = open_error(R"({"w":{"dtype":"U8","shape":[4294967296,4294967296],"data_offsets":[0,0]}})", "",
                 Status::kOutOfRange);
  EXPECT_HAS(e.message, "needs more than");
}

TEST_F(SafeTensorsTest, DataOffsetsMalformed) {
  Error e = open_error(R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[0]}})",
                       std::string(4, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "tensor 'w': data_offsets is array [0], expected [begin, end]");
  e = open_error(R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[-4,0]}})", std::string(4, '\0'),
                 Status::kParseError);
  EXPECT_HAS(e.message, "data_offsets is array [-4,0]");
  e = open_error(R"({"w":{"dtype":"F32","shape":[1],"data_offsets":"0-4"}})", std::string(4, '\0'),
                 Status::kParseError);
  EXPECT_HAS(e.message, "data_offsets is string");
  e = open_error(R"({"w":{"dtype":"F32","shape":[0],"data_offsets":[8,4]}})", std::string(8, '\0'),
                 Status::kParseError);
  EXPECT_HAS(e.message, "tensor 'w': data_offsets [8, 4] are not ordered");
}

TEST_F(SafeTensorsTest, OffsetsNotMatchingNumel) {
  Error e = open_error(
      R"({"blocks.0.attn.qkv.weight":{"dtype":"F32","shape":[2304,768],"data_offsets":[0,100]}})",
      std::string(100, '\0'), Status::kParseError);
  EXPECT_HAS(e.message,
             "tensor 'blocks.0.attn.qkv.weight': data_offsets [0, 100] hold 100 bytes, shape "
             "[2304, 768] F32 needs 7077888");
  e = open_error(R"({"h":{"dtype":"F16","shape":[3],"data_offsets":[0,12]}})",
                 std::string(12, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "hold 12 bytes, shape [3] F16 needs 6");
}

TEST_F(SafeTensorsTest, OverlappingTensors) {
  Error e = open_error(R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]},)"
                       R"("b":{"dtype":"F32","shape":[4],"data_offsets":[8,24]}})",
                       std::string(24, '\0'), Status::kParseError);
  EXPECT_HAS(e.message,
             "tensors 'a' (data_offsets [0, 16]) and 'b' (data_offsets [8, 24]) overlap");
  // Listed out of offset order, and the overlap is not between neighbours in the file.
  e = open_error(R"({"c":{"dtype":"U8","shape":[4],"data_offsets":[28,32]},)"
                 R"("x":{"dtype":"U8","shape":[12],"data_offsets":[0,12]},)"
                 R"("z":{"dtype":"U8","shape":[0],"data_offsets":[5,5]},)"
                 R"("y":{"dtype":"U8","shape":[4],"data_offsets":[11,15]}})",
                 std::string(32, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "tensors 'x' (data_offsets [0, 12]) and 'y' (data_offsets [11, 15])");
  // Same begin.
  e = open_error(R"({"p":{"dtype":"U8","shape":[2],"data_offsets":[0,2]},)"
                 R"("q":{"dtype":"U8","shape":[2],"data_offsets":[0,2]}})",
                 std::string(2, '\0'), Status::kParseError);
  EXPECT_HAS(e.message, "overlap");
}

TEST_F(SafeTensorsTest, AdjacentAndEmptyTensorsDoNotOverlap) {
  const std::string p =
      write("ok.safetensors", file_image(R"({"a":{"dtype":"U8","shape":[2],"data_offsets":[0,2]},)"
                                         R"("e":{"dtype":"U8","shape":[0],"data_offsets":[1,1]},)"
                                         R"("b":{"dtype":"U8","shape":[2],"data_offsets":[2,4]}})",
                                         "abcd"));
  auto st = SafeTensors::open(p);
  ASSERT_TRUE(st) << st.error().message;
  EXPECT_EQ(st->tensors().size(), 3u);
}

TEST_F(SafeTensorsTest, MetadataMustBeAnObjectOfStrings) {
  Error e = open_error(R"({"__metadata__": ["a"]})", "", Status::kParseError);
  EXPECT_HAS(e.message, "__metadata__ is array");
  e = open_error(R"({"__metadata__": {"epoch": 3}})", "", Status::kParseError);
  EXPECT_HAS(e.message, "__metadata__ value of 'epoch' is number 3, expected a string");
}

// ---------------------------------------------------------------------------------------------
// read_f32 and check_tensors.

class CheckTensorsTest : public SafeTensorsTest {
 protected:
  void SetUp() override {
    SafeTensorsTest::SetUp();
    static const std::vector<float> f(768 * 3 * 16 * 16, 0.25f);
    static const std::vector<std::int64_t> idx = {1, 2, 3};
    const std::vector<TensorWrite> tw = {
        {"patch_embed.proj.weight", DType::kF32, {768, 3, 16, 16}, f.data()},
        {"cls_token", DType::kBF16, {1, 1, 768}, f.data()},
        {"pos_ids", DType::kI64, {3}, idx.data()},
    };
    ASSERT_TRUE(write_safetensors(path("model.safetensors"), tw));
    auto st = SafeTensors::open(path("model.safetensors"));
    ASSERT_TRUE(st) << st.error().message;
    sut_.emplace_back(std::move(*st));
  }
  std::vector<SafeTensors> sut_;
};

TEST_F(CheckTensorsTest, AcceptsExactMatchWithF16AndBF16) {
  const std::vector<TensorSpec> spec = {{"cls_token", {1, 1, 768}},
                                        {"patch_embed.proj.weight", {768, 3, 16, 16}}};
  // pos_ids is I64: remove it from consideration by writing a file without it.
  const std::vector<float> f(768, 1.0f);
  std::vector<float> big(768 * 3 * 16 * 16, 1.0f);
  const std::vector<TensorWrite> tw = {
      {"patch_embed.proj.weight", DType::kF16, {768, 3, 16, 16}, big.data()},
      {"cls_token", DType::kBF16, {1, 1, 768}, f.data()}};
  ASSERT_TRUE(write_safetensors(path("good.safetensors"), tw));
  auto st = SafeTensors::open(path("good.safetensors"));
  ASSERT_TRUE(st);
  const Result r = check_tensors(*st, spec);
  EXPECT_TRUE(r) << r.error().message;
}

TEST_F(CheckTensorsTest, MissingTensor) {
  const std::vector<TensorSpec> spec = {{"patch_embed.proj.weight", {768, 3, 16, 16}},
                                        {"cls_token", {1, 1, 768}},
                                        {"pos_ids", {3}},
                                        {"norm.weight", {768}}};
  const Result r = check_tensors(sut_[0], spec);
  ASSERT_FALSE(r);
  // pos_ids (I64) comes first in the expected order.
  EXPECT_EQ(r.error().code, Status::kDTypeMismatch);
  EXPECT_HAS(r.error().message,
             "tensor 'pos_ids': dtype I64 not accepted (expected F32, F16 or BF16)");
  EXPECT_HAS(r.error().message, "(and 1 more problem)");

  const std::vector<TensorSpec> spec2 = {{"norm.weight", {768}},
                                         {"patch_embed.proj.weight", {768, 3, 16, 16}},
                                         {"cls_token", {1, 1, 768}},
                                         {"pos_ids", {3}}};
  const Result r2 = check_tensors(sut_[0], spec2);
  ASSERT_FALSE(r2);
  EXPECT_EQ(r2.error().code, Status::kNotFound);
  EXPECT_HAS(r2.error().message,
             "model.safetensors: missing tensor 'norm.weight' (expected shape [768])");
}

TEST_F(CheckTensorsTest, UnexpectedTensorReportedAfterExpectedOnes) {
  const std::vector<TensorSpec> spec = {{"patch_embed.proj.weight", {768, 3, 16, 16}}};
  const Result r = check_tensors(sut_[0], spec);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kUnexpected);
  EXPECT_HAS(r.error().message,
             "unexpected tensor 'cls_token' (shape [1, 1, 768], BF16) not used by the model");
  EXPECT_HAS(r.error().message, "(and 1 more problem)");  // pos_ids
}

TEST_F(CheckTensorsTest, WrongShape) {
  const std::vector<TensorSpec> spec = {
      {"patch_embed.proj.weight", {768, 3, 14, 14}}, {"cls_token", {1, 1, 768}}, {"pos_ids", {3}}};
  const Result r = check_tensors(sut_[0], spec);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kShapeMismatch);
  EXPECT_HAS(r.error().message,
             "tensor 'patch_embed.proj.weight': expected shape [768, 3, 14, 14], got [768, 3, 16, "
             "16]");
  EXPECT_HAS(r.error().message, "(and 1 more problem)");  // pos_ids dtype
}

TEST_F(CheckTensorsTest, ManyProblemsAreCounted) {
  const std::vector<TensorSpec> spec = {{"a", {1}}, {"b", {2}}};
  const Result r = check_tensors(sut_[0], spec);
  ASSERT_FALSE(r);
  EXPECT_HAS(r.error().message, "missing tensor 'a' (expected shape [1]) (and 4 more problems)");
}

TEST_F(CheckTensorsTest, ReadF32RejectsOtherDTypesAndBadRequests) {
  const SafeTensors& st = sut_[0];
  std::vector<float> out(768 * 3 * 16 * 16);
  Result r = st.read_f32(*st.find("pos_ids"), out.data());
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kDTypeMismatch);
  EXPECT_HAS(r.error().message, "tensor 'pos_ids': dtype I64 cannot be read as f32");

  const std::int64_t wrong[] = {1, 768};
  r = st.read_f32("cls_token", wrong, out.data());
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kShapeMismatch);
  EXPECT_HAS(r.error().message, "tensor 'cls_token': expected shape [1, 768], got [1, 1, 768]");

  r = st.read_f32("head.weight", wrong, out.data());
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kNotFound);
  EXPECT_HAS(r.error().message, "missing tensor 'head.weight' (expected shape [1, 768])");

  // A TensorInfo that does not describe this file's data: no read outside the mapping.
  TensorInfo foreign{"x", DType::kF32, {4}, 1u << 30, (1u << 30) + 16};
  r = st.read_f32(foreign, out.data());
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kInvalidArgument);
  TensorInfo inconsistent{"y", DType::kF32, {1000}, 0, 16};
  EXPECT_EQ(st.read_f32(inconsistent, out.data()).error().code, Status::kInvalidArgument);
  TensorInfo negative{"z", DType::kF32, {-1}, 0, 0};
  EXPECT_EQ(negative.numel(), -1);
  EXPECT_EQ(st.read_f32(negative, out.data()).error().code, Status::kInvalidArgument);
  EXPECT_EQ(st.read_f32(*st.find("cls_token"), nullptr).error().code, Status::kInvalidArgument);

  // The BF16 tensor holds the f32 bit patterns' halves; 0.25f as BF16 pairs reads as
  // [lower half, upper half] = [0x0000 -> 0.0f, 0x3e80 -> 0.25f].
  ASSERT_TRUE(st.read_f32(*st.find("cls_token"), out.data()));
  EXPECT_EQ(out[0], 0.0f);
  EXPECT_EQ(out[1], 0.25f);
}

// ---------------------------------------------------------------------------------------------
// Writer failures.

TEST_F(SafeTensorsTest, WriterFailsCleanlyOnBadPathOrInput) {
  const std::vector<float> a = {1.0f};
  const std::vector<TensorWrite> ok = {{"a", DType::kF32, {1}, a.data()}};
  const std::string missing_dir = path("no/such/dir/w.safetensors");
  Result r = write_safetensors(missing_dir, ok);
  ASSERT_FALSE(r);
  EXPECT_EQ(r.error().code, Status::kIoError);
  EXPECT_HAS(r.error().message, missing_dir);
  EXPECT_HAS(r.error().message, "No such file or directory");

  const std::string p = path("w.safetensors");
  struct Case {
    std::vector<TensorWrite> t;
    const char* part;
  };
  const Case cases[] = {
      {{{"a", DType::kF32, {1}, a.data()}, {"a", DType::kF32, {1}, a.data()}}, "given twice"},
      {{{"a", DType::kF32, {1}, nullptr}}, "data is null"},
      {{{"a", DType::kF32, {-1}, a.data()}}, "invalid shape [-1]"},
      {{{"__metadata__", DType::kF32, {1}, a.data()}}, "reserved"},
      {{{"bad\xff", DType::kF32, {1}, a.data()}}, "not valid UTF-8"},
      {{{"a", static_cast<DType>(77), {1}, a.data()}}, "invalid dtype value 77"},
      {{{"a", DType::kF32, {1ll << 31, 1ll << 31}, a.data()}}, "too large"},
  };
  for (const Case& c : cases) {
    r = write_safetensors(p, c.t);
    ASSERT_FALSE(r) << c.part;
    EXPECT_EQ(r.error().code, Status::kInvalidArgument);
    EXPECT_HAS(r.error().message, c.part);
    EXPECT_FALSE(fs::exists(p));
    EXPECT_FALSE(fs::exists(p + ".tmp"));
  }
  r = write_safetensors(p, ok, {{"k", "\xc3"}});
  ASSERT_FALSE(r);
  EXPECT_HAS(r.error().message, "__metadata__ entry 'k' is not valid UTF-8");
}

TEST_F(SafeTensorsTest, WriterReplacesAnExistingFile) {
  const std::string p = write("w.safetensors", "old contents");
  const std::vector<float> a = {3.0f};
  const std::vector<TensorWrite> tw = {{"a", DType::kF32, {1}, a.data()}};
  ASSERT_TRUE(write_safetensors(p, tw));
  auto st = SafeTensors::open(p);
  ASSERT_TRUE(st) << st.error().message;
  EXPECT_EQ(st->tensors().size(), 1u);
}

// ---------------------------------------------------------------------------------------------
// Random corruption of a valid header: open() returns a value or an Error, never crashes, and
// whatever it accepts can be read without leaving the mapping (ASan/UBSan builds check that).

TEST_F(SafeTensorsTest, RandomHeaderCorruptionNeverCrashes) {
  const std::vector<float> a(12, 1.0f);
  const std::vector<std::uint16_t> b(7, 0x3c00);
  const std::vector<TensorWrite> tw = {{"blocks.0.attn.qkv.weight", DType::kF32, {3, 4}, a.data()},
                                       {"cls", DType::kF16, {7}, b.data()},
                                       {"bias", DType::kBF16, {7}, b.data()}};
  ASSERT_TRUE(write_safetensors(path("valid.safetensors"), tw, {{"format", "pt"}}));
  const std::string valid = read(path("valid.safetensors"));
  std::uint64_t n = 0;
  std::memcpy(&n, valid.data(), 8);

  const std::uint32_t seed = 20240611;
  std::cout << "[ seed     ] " << seed << "\n";
  std::mt19937 rng(seed);
  const char kTokens[] = "{}[]\",:-0123456789eE. \\\x00\xff";
  int accepted = 0, rejected = 0;
  std::vector<float> out;
  for (int iter = 0; iter < 400; ++iter) {
    std::string bytes = valid;
    const int edits = 1 + static_cast<int>(rng() % 4);
    for (int k = 0; k < edits; ++k) {
      const std::uint32_t kind = rng() % 8;
      if (kind == 0) {  // the length field
        bytes[rng() % 8] = static_cast<char>(rng());
      } else if (kind <= 3) {  // a random byte in the header
        bytes[8 + rng() % n] = static_cast<char>(rng());
      } else if (kind <= 6) {  // a JSON-ish token in the header
        bytes[8 + rng() % n] = kTokens[rng() % (sizeof(kTokens) - 1)];
      } else {  // truncate somewhere
        bytes.resize(rng() % bytes.size());
      }
    }
    const std::string p = write("fuzz.safetensors", bytes);
    auto st = SafeTensors::open(p);
    if (!st) {
      ++rejected;
      EXPECT_FALSE(st.error().message.empty());
      EXPECT_NE(st.error().code, Status::kOk);
      continue;
    }
    ++accepted;
    for (const TensorInfo& t : st->tensors()) {
      ASSERT_GE(t.numel(), 0);
      ASSERT_LE(static_cast<std::uint64_t>(t.numel()) * dtype_size(t.dtype), bytes.size());
      out.resize(static_cast<std::size_t>(t.numel()));
      (void)st->read_f32(t, out.data());
    }
  }
  std::cout << "[ corrupt  ] accepted " << accepted << ", rejected " << rejected << "\n";
  EXPECT_GT(rejected, 200);  // most corruptions must be caught
  EXPECT_GT(accepted, 0);    // e.g. edits inside padding or string contents
}

// ---------------------------------------------------------------------------------------------
// Names.

TEST(StatusTest, EveryCodeHasADistinctName) {
  std::vector<std::string> names;
  for (int s = 0; s <= static_cast<int>(Status::kInternal); ++s) {
    names.emplace_back(to_string(static_cast<Status>(s)));
    EXPECT_FALSE(names.back().empty());
    EXPECT_NE(names.back(), "Unknown") << s;
  }
  std::sort(names.begin(), names.end());
  EXPECT_EQ(std::unique(names.begin(), names.end()), names.end());
  EXPECT_STREQ(to_string(Status::kShapeMismatch), "ShapeMismatch");
  EXPECT_STREQ(to_string(static_cast<Status>(999)), "Unknown");
}

TEST(DTypeTest, SpellingsAndSizes) {
  EXPECT_STREQ(to_string(DType::kF32), "F32");
  EXPECT_STREQ(to_string(DType::kBF16), "BF16");
  EXPECT_STREQ(to_string(DType::kBool), "BOOL");
  EXPECT_EQ(dtype_size(DType::kF32), 4u);
  EXPECT_EQ(dtype_size(DType::kF16), 2u);
  EXPECT_EQ(dtype_size(DType::kBF16), 2u);
  EXPECT_EQ(dtype_size(DType::kF64), 8u);
  EXPECT_EQ(dtype_size(DType::kI64), 8u);
  EXPECT_EQ(dtype_size(DType::kI32), 4u);
  EXPECT_EQ(dtype_size(DType::kI16), 2u);
  EXPECT_EQ(dtype_size(DType::kI8), 1u);
  EXPECT_EQ(dtype_size(DType::kU8), 1u);
  EXPECT_EQ(dtype_size(DType::kBool), 1u);
}

}  // namespace
}  // namespace anomnovic::runtime
