// tools/safetensors_to_f16.py (how a shipped model directory is brought under the size limit):
// F32 tensors become F16 rounded to nearest even, other dtypes and names are kept, the runtime's
// read_f32 widens them back; out-of-range values are an error naming the tensor, nothing
// written. Needs a python3 with numpy (the one found at configure time); skips otherwise.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <string>
#include <vector>

#include "anomnovic/runtime/safetensors.hpp"
#include "run_command.hpp"

namespace anomnovic {
namespace {

namespace fs = std::filesystem;

TEST(SafetensorsToF16, RoundsFloatTensorsKeepsTheRest) {
  if (std::strlen(ANOMNOVIC_TORCH_PYTHON) == 0) GTEST_SKIP() << "no python3 with numpy";
  const std::string dir =
      (fs::temp_directory_path() / ("anomnovic_f16_" + std::to_string(getpid()))).string();
  fs::remove_all(dir);
  fs::create_directories(dir);
  // Values: exact in F16, needing rounding (1/3, 0.1), the largest F16, a subnormal, zero.
  const std::vector<float> a = {1.0f, -2.5f, 1.0f / 3.0f, 0.1f, 65504.0f, 3e-6f, 0.0f, -7.0f};
  const std::vector<std::int64_t> ids = {1, -2, 1LL << 40};
  const std::vector<float> big = {1.0f, 70000.0f};
  const runtime::TensorWrite w[] = {{"w", runtime::DType::kF32, {2, 4}, a.data()},
                                    {"ids", runtime::DType::kI64, {3}, ids.data()}};
  ASSERT_TRUE(runtime::write_safetensors(dir + "/in.safetensors", w));
  const testing::RunResult r =
      testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " '" + ANOMNOVIC_F16_TOOL + "' '" +
                           dir + "/in.safetensors' '" + dir + "/out.safetensors'");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  auto st = runtime::SafeTensors::open(dir + "/out.safetensors");
  ASSERT_TRUE(st) << st.error().message;
  const runtime::TensorInfo* t = st->find("w");
  ASSERT_NE(t, nullptr);
  EXPECT_EQ(t->dtype, runtime::DType::kF16);
  EXPECT_EQ(t->shape, (std::vector<std::int64_t>{2, 4}));
  std::vector<float> got(a.size());
  ASSERT_TRUE(st->read_f32(*t, got.data()));
  // Nearest F16 values, worked out by hand (10-bit mantissa).
  const float want[] = {
      1.0f, -2.5f, 0.333251953125f, 0.0999755859375f, 65504.0f, 2.98023223876953125e-6f,
      0.0f, -7.0f};
  for (std::size_t i = 0; i < a.size(); ++i) EXPECT_EQ(got[i], want[i]) << i;
  const runtime::TensorInfo* ti = st->find("ids");
  ASSERT_NE(ti, nullptr);
  EXPECT_EQ(ti->dtype, runtime::DType::kI64);

  // Out of the F16 range: an error naming the tensor, no output file.
  const runtime::TensorWrite wb[] = {{"too_big", runtime::DType::kF32, {2}, big.data()}};
  ASSERT_TRUE(runtime::write_safetensors(dir + "/big.safetensors", wb));
  const testing::RunResult rb =
      testing::run_command(std::string(ANOMNOVIC_TORCH_PYTHON) + " '" + ANOMNOVIC_F16_TOOL + "' '" +
                           dir + "/big.safetensors' '" + dir + "/big16.safetensors'");
  EXPECT_EQ(rb.exit_code, 1) << rb.output;
  EXPECT_NE(rb.output.find("tensor 'too_big' has values beyond the F16 range"), std::string::npos)
      << rb.output;
  EXPECT_FALSE(fs::exists(dir + "/big16.safetensors"));
  fs::remove_all(dir);
}

}  // namespace
}  // namespace anomnovic
