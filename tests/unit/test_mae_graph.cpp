// MAE graph: config parsing, load errors, determinism, no allocation per run, ISA agreement.
// (Agreement with an independent implementation is in tests/golden/test_mae_golden.cpp.)
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "random_mae.hpp"

namespace anomnovic::runtime {
namespace {

using kernels::Isa;

std::string temp_dir(const std::string& name) {
  const auto dir = std::filesystem::temp_directory_path() /
                   ("anomnovic_test_" + name + "_" + std::to_string(getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir.string();
}

MaeConfig small_config() {
  MaeConfig c;
  c.image_size = 32;
  c.patch_size = 8;  // 16 patches + CLS = 17 tokens
  c.enc_width = 64;
  c.enc_depth = 2;
  c.enc_heads = 2;  // head_dim 32
  c.dec_width = 48;
  c.dec_depth = 2;
  c.dec_heads = 3;  // head_dim 16
  return c;
}

std::unique_ptr<WorkerPool> make_pool(int threads) {
  WorkerPoolConfig pc;
  pc.threads = threads;
  auto pool = WorkerPool::create(pc);
  return pool ? std::move(*pool) : nullptr;
}

std::vector<float> random_input(const MaeModel& m, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> x(m.input_floats_per_item());
  for (float& v : x) v = normal(rng);
  return x;
}

std::vector<float> run_once(MaeModel& m, const std::vector<float>& input) {
  std::memcpy(m.input(), input.data(), input.size() * sizeof(float));
  m.run(1);
  return std::vector<float>(m.output(), m.output() + m.output_floats_per_item());
}

// A child process that keeps one core busy until killed (or for 120 s at most).
class BusyCore {
 public:
  BusyCore() {
    pid_ = fork();
    if (pid_ == 0) {
      alarm(120);
      volatile unsigned long x = 0;
      for (;;) x = x + 1;
    }
  }
  ~BusyCore() {
    if (pid_ > 0) {
      kill(pid_, SIGKILL);
      waitpid(pid_, nullptr, 0);
    }
  }

 private:
  pid_t pid_ = -1;
};

void expect_bitwise_equal(const std::vector<float>& a, const std::vector<float>& b,
                          const std::string& what) {
  ASSERT_EQ(a.size(), b.size());
  EXPECT_EQ(std::memcmp(a.data(), b.data(), a.size() * sizeof(float)), 0) << what;
}

// ---- config ------------------------------------------------------------------------------

TEST(MaeConfigTest, WrittenConfigParsesBackIdentically) {
  const std::string dir = temp_dir("cfg");
  MaeConfig c = small_config();
  c.layer_norm_eps = 1e-5;
  ASSERT_TRUE(write_mae_config(c, dir + "/config.json"));
  auto back = parse_mae_config(dir + "/config.json");
  ASSERT_TRUE(back) << back.error().message;
  EXPECT_EQ(back->enc_width, 64);
  EXPECT_EQ(back->dec_heads, 3);
  EXPECT_DOUBLE_EQ(back->layer_norm_eps, 1e-5);
  EXPECT_FLOAT_EQ(back->input_std[2], 0.225f);
  EXPECT_EQ(back->tokens(), 17);
}

TEST(MaeConfigTest, PaperConfigurationHas28Point6GFlop) {
  MaeConfig c;  // defaults: 6 x 768/12, 8 x 512/16, 224 px, patch 16, 5 channels
  EXPECT_NEAR(c.flops() / 1e9, 28.6, 0.1);  // models.md §5
}

struct BadConfigCase {
  std::string edit_from;
  std::string edit_to;
  std::string expected_message;
  friend void PrintTo(const BadConfigCase& c, std::ostream* os) { *os << c.expected_message; }
};

class MaeConfigErrorTest : public ::testing::TestWithParam<BadConfigCase> {};

TEST_P(MaeConfigErrorTest, NamesTheFileAndTheField) {
  const std::string dir = temp_dir("badcfg");
  ASSERT_TRUE(write_mae_config(small_config(), dir + "/config.json"));
  std::ifstream in(dir + "/config.json");
  std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const auto pos = text.find(GetParam().edit_from);
  ASSERT_NE(pos, std::string::npos);
  text.replace(pos, GetParam().edit_from.size(), GetParam().edit_to);
  std::ofstream(dir + "/config.json") << text;
  auto r = parse_mae_config(dir + "/config.json");
  ASSERT_FALSE(r);
  EXPECT_NE(r.error().message.find(dir + "/config.json"), std::string::npos) << r.error().message;
  EXPECT_NE(r.error().message.find(GetParam().expected_message), std::string::npos)
      << r.error().message;
}

INSTANTIATE_TEST_SUITE_P(
    Cases, MaeConfigErrorTest,
    ::testing::Values(
        BadConfigCase{"\"patch_size\": 8", "\"patch_size\": 7",
                      "image_size 32 is not a multiple of patch_size 7"},
        BadConfigCase{"\"patch_size\": 8", "\"patch_sz\": 8", "field 'patch_sz': unknown field"},
        BadConfigCase{"\"mlp_ratio\": 4.0,", "", "field 'mlp_ratio': missing"},
        BadConfigCase{"\"heads\": 3", "\"heads\": 5", "field 'decoder.heads': width 48"},
        BadConfigCase{"\"mae_vit\"", "\"clip_vit\"", "expected \"mae_vit\", got \"clip_vit\""},
        BadConfigCase{"\"image_size\": 32", "\"image_size\": \"32\"",
                      "field 'image_size': expected an integer, got \"32\""},
        BadConfigCase{"{", "[", "not valid JSON"}),
    [](const ::testing::TestParamInfo<BadConfigCase>& param_info) {
      return "case" + std::to_string(param_info.index);
    });

// ---- loading -----------------------------------------------------------------------------

TEST(MaeLoadTest, WeightsOfAnotherConfigAreRejectedByTensorName) {
  const std::string dir = temp_dir("mismatch");
  ASSERT_TRUE(testing::write_random_mae(small_config(), dir, 1));
  MaeConfig other = small_config();
  other.enc_width = 32;
  other.enc_heads = 1;
  ASSERT_TRUE(write_mae_config(other, dir + "/config.json"));
  auto pool = make_pool(1);
  auto m = MaeModel::load(dir, *pool, {});
  ASSERT_FALSE(m);
  EXPECT_EQ(m.error().code, Status::kShapeMismatch) << m.error().message;
  EXPECT_NE(m.error().message.find("cls_token"), std::string::npos) << m.error().message;
}

TEST(MaeLoadTest, MissingDirectoryNamesTheFile) {
  auto pool = make_pool(1);
  auto m = MaeModel::load("/nonexistent/anomnovic-model", *pool, {});
  ASSERT_FALSE(m);
  EXPECT_NE(m.error().message.find("/nonexistent/anomnovic-model/config.json"), std::string::npos);
}

// ---- determinism and allocation ----------------------------------------------------------

class MaeIsaTest : public ::testing::TestWithParam<Isa> {
 protected:
  void SetUp() override {
    if (!kernels::isa_supported(GetParam())) GTEST_SKIP() << "CPU lacks this ISA";
    dir_ = temp_dir(std::string("isa_") + kernels::to_string(GetParam()));
    ASSERT_TRUE(testing::write_random_mae(small_config(), dir_, 7));
  }
  std::unique_ptr<MaeModel> load(WorkerPool& pool, Placement placement) {
    MaeOptions o;
    o.isa = GetParam();
    o.placement = placement;
    auto m = MaeModel::load(dir_, pool, o);
    EXPECT_TRUE(m) << m.error().message;
    return m ? std::move(*m) : nullptr;
  }
  std::string dir_;
};

TEST_P(MaeIsaTest, OutputIsBitIdenticalAcrossRunsThreadsAndPlacements) {
  auto pool1 = make_pool(1);
  auto pool2 = make_pool(2);
  auto ref_model = load(*pool1, Placement::kStatic);
  ASSERT_NE(ref_model, nullptr);
  const std::vector<float> input = random_input(*ref_model, 3);
  const std::vector<float> ref = run_once(*ref_model, input);
  for (int i = 0; i < 20; ++i) expect_bitwise_equal(run_once(*ref_model, input), ref, "rerun");
  for (Placement pl : {Placement::kStatic, Placement::kDynamic}) {
    auto m = load(*pool2, pl);
    for (int i = 0; i < 20; ++i) {
      expect_bitwise_equal(run_once(*m, input), ref, std::string("2 threads ") + to_string(pl));
    }
  }
}

TEST_P(MaeIsaTest, RunDoesNotAllocateOver100Runs) {
  auto pool = make_pool(2);
  auto m = load(*pool, Placement::kDynamic);
  ASSERT_NE(m, nullptr);
  const std::vector<float> input = random_input(*m, 5);
  std::memcpy(m->input(), input.data(), input.size() * sizeof(float));
  m->run(1);  // warm-up
  testing::AllocCounter counter;
  for (int i = 0; i < 100; ++i) m->run(1);
  EXPECT_EQ(counter.allocations(), 0u);
  EXPECT_EQ(counter.frees(), 0u);
}

TEST_P(MaeIsaTest, AgreesWithTheScalarReferencePath) {
  auto pool = make_pool(1);
  auto m = load(*pool, Placement::kStatic);
  MaeOptions o;
  o.isa = Isa::kScalar;
  auto ref = MaeModel::load(dir_, *pool, o);
  ASSERT_TRUE(ref);
  const std::vector<float> input = random_input(*m, 11);
  const std::vector<float> got = run_once(*m, input);
  const std::vector<float> want = run_once(**ref, input);
  double err = 0, norm = 0;
  for (std::size_t i = 0; i < got.size(); ++i) {
    err += (got[i] - want[i]) * double(got[i] - want[i]);
    norm += want[i] * double(want[i]);
    ASSERT_TRUE(std::isfinite(got[i]));
  }
  // fp32 with a different summation order (FMA, blocking) in ~10 layers: relative L2 error
  // ~1e-6 expected; 1e-5 leaves room and still catches any indexing or epilogue bug (~1).
  EXPECT_LT(std::sqrt(err / norm), 1e-5);
}

INSTANTIATE_TEST_SUITE_P(AllIsas, MaeIsaTest,
                         ::testing::Values(Isa::kScalar, Isa::kAvx2, Isa::kAvx512),
                         [](const auto& param_info) {
                           return std::string(kernels::to_string(param_info.param));
                         });

TEST(MaeBatchTest, EachBatchItemEqualsItsBatchOneResult) {
  const std::string dir = temp_dir("batch");
  ASSERT_TRUE(testing::write_random_mae(small_config(), dir, 9));
  auto pool = make_pool(2);
  MaeOptions o;
  o.isa = kernels::best_isa();
  o.max_batch = 3;
  auto m = MaeModel::load(dir, *pool, o);
  ASSERT_TRUE(m) << m.error().message;
  std::vector<std::vector<float>> inputs, singles;
  for (unsigned s = 0; s < 3; ++s) {
    inputs.push_back(random_input(**m, 100 + s));
    singles.push_back(run_once(**m, inputs.back()));
  }
  const TensorView in = (*m)->input_view();
  ASSERT_EQ(in.shape[0], 3);
  ASSERT_EQ(in[0].numel(), static_cast<std::int64_t>((*m)->input_floats_per_item()));
  for (int b = 0; b < 3; ++b) {
    std::memcpy(in[b].data, inputs[b].data(), inputs[b].size() * sizeof(float));
  }
  (*m)->run(3);
  const ConstTensorView out = (*m)->output_view();
  EXPECT_EQ(out.shape[1], 5);
  for (int b = 0; b < 3; ++b) {
    std::vector<float> got(out[b].data, out[b].data + out[b].numel());
    expect_bitwise_equal(got, singles[b], "batch item " + std::to_string(b));
  }
}

// The paper configuration on the best ISA, with another process keeping a core busy.
TEST(MaePaperConfigTest, BitIdenticalAcrossThreadsAndPlacementsUnderForeignLoad) {
  const std::string dir = temp_dir("paper");
  ASSERT_TRUE(testing::write_random_mae(MaeConfig{}, dir, 42));
  auto pool1 = make_pool(1);
  auto pool2 = make_pool(2);
  MaeOptions o;
  o.isa = kernels::best_isa();
  auto m1 = MaeModel::load(dir, *pool1, o);
  ASSERT_TRUE(m1) << m1.error().message;
  const std::vector<float> input = random_input(**m1, 1);
  const std::vector<float> ref = run_once(**m1, input);
  std::vector<std::unique_ptr<MaeModel>> models;
  for (Placement pl : {Placement::kStatic, Placement::kDynamic}) {
    o.placement = pl;
    auto m = MaeModel::load(dir, *pool2, o);
    ASSERT_TRUE(m);
    models.push_back(std::move(*m));
  }
  {
    BusyCore busy;
    for (int i = 0; i < 10; ++i) {
      for (auto& m : models) expect_bitwise_equal(run_once(*m, input), ref, "under load");
    }
  }
  for (int i = 0; i < 20; ++i) expect_bitwise_equal(run_once(**m1, input), ref, "rerun");
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace anomnovic::runtime
