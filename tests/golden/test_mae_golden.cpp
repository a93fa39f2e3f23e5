// Golden: our MAE graph against an independent libtorch (torch::nn) implementation with the
// same random weights, exported to safetensors by this test. Paper configuration: encoder
// 6 x 768 / 12 heads, decoder 8 x 512 / 16 heads, MLP ratio 4, 224 px, patch 16, 5 channels.
#include <gtest/gtest.h>
#include <torch/torch.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <vector>

#include "anomnovic/component/mae_shifts.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/training/torch_mae.hpp"

namespace anomnovic {
namespace {

struct Diff {
  double rel_l2 = 0;
  double max_abs = 0;
  double ref_rms = 0;
};

Diff compare(const float* got, const torch::Tensor& want_t) {
  const torch::Tensor want = want_t.contiguous();
  const float* w = want.data_ptr<float>();
  const std::int64_t n = want.numel();
  double err = 0, norm = 0, max_abs = 0;
  for (std::int64_t i = 0; i < n; ++i) {
    const double d = static_cast<double>(got[i]) - w[i];
    err += d * d;
    norm += static_cast<double>(w[i]) * w[i];
    max_abs = std::max(max_abs, std::fabs(d));
  }
  return {std::sqrt(err / norm), max_abs, std::sqrt(norm / n)};
}

class MaeGoldenTest : public ::testing::TestWithParam<kernels::Isa> {};

TEST_P(MaeGoldenTest, PaperConfigurationMatchesLibtorch) {
  const kernels::Isa isa = GetParam();
  if (!kernels::isa_supported(isa)) GTEST_SKIP() << "CPU lacks this ISA";
  torch::set_num_threads(1);
  torch::NoGradGuard no_grad;
  const std::string dir =
      (std::filesystem::temp_directory_path() / ("anomnovic_golden_" + std::to_string(getpid())))
          .string();
  training::MaeConfig tc;  // paper configuration
  auto ref = std::make_shared<training::TorchMae>(tc, /*seed=*/20261213);
  ref->eval();
  ASSERT_TRUE(training::export_mae(*ref, tc, dir));

  torch::manual_seed(7);
  const torch::Tensor x = torch::randn({2, 3, 224, 224});
  const torch::Tensor want = ref->forward(x);  // [2, 5, 224, 224]
  ASSERT_EQ(want.size(1), 5);

  runtime::WorkerPoolConfig pc;
  pc.threads = 2;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  runtime::MaeOptions o;
  o.isa = isa;
  o.max_batch = 2;
  auto model = runtime::MaeModel::load(dir, **pool, o);
  ASSERT_TRUE(model) << model.error().message;
  std::memcpy((*model)->input(), x.contiguous().data_ptr<float>(), x.numel() * sizeof(float));
  (*model)->run(2);

  const Diff d = compare((*model)->output(), want);
  std::printf("isa %s: relative L2 error %.3g, max |diff| %.3g (output rms %.3g)\n",
              kernels::to_string(isa), d.rel_l2, d.max_abs, d.ref_rms);
  // Bound: fp32 with different (but fixed) summation orders. Each dot product of length K
  // carries a relative error of order sqrt(K) * 2^-24 ~ 3e-6 (K = 3072) and 14 residual
  // blocks plus layer norms pass it on without growing it much: measured ~1e-6.
  // 2e-5 is an order of magnitude above that and several orders below any real bug (a
  // wrong index, a missed bias or a wrong GELU give errors of 1e-2 to 1).
  EXPECT_LT(d.rel_l2, 2e-5);
  // Worst element: measured ~5e-6 at output rms ~0.8; 1e-4 x rms keeps a 20x margin.
  EXPECT_LT(d.max_abs, 1e-4 * std::max(1.0, d.ref_rms));
  std::filesystem::remove_all(dir);
}

// The shift ensemble (component::MaeShifts: our copies, batching and averaging loops) against
// training::shift_ensemble (torch pad / slice / sigmoid / logit) on the same random MAE.
TEST(MaeShiftsGolden, MatchesLibtorchReference) {
  torch::set_num_threads(1);
  torch::NoGradGuard no_grad;
  const std::string dir =
      (std::filesystem::temp_directory_path() / ("anomnovic_shifts_" + std::to_string(getpid())))
          .string();
  training::MaeConfig tc;
  tc.image_size = 64;
  tc.enc_width = 64;
  tc.enc_depth = 2;
  tc.enc_heads = 2;
  tc.dec_width = 64;
  tc.dec_depth = 1;
  tc.dec_heads = 2;
  auto ref = std::make_shared<training::TorchMae>(tc, /*seed=*/99);
  ref->eval();
  ASSERT_TRUE(training::export_mae(*ref, tc, dir));
  runtime::WorkerPoolConfig pc;
  pc.threads = 2;
  auto pool = runtime::WorkerPool::create(pc);
  ASSERT_TRUE(pool);
  runtime::MaeOptions o;
  o.max_batch = 16;
  auto model = runtime::MaeModel::load(dir, **pool, o);
  ASSERT_TRUE(model) << model.error().message;
  struct Case {
    int k;
    double zoom;
  };
  for (const Case cs : {Case{1, 1.0}, Case{2, 1.0}, Case{4, 1.0}, Case{1, 1.41}, Case{2, 1.6}}) {
    auto sh = component::MaeShifts::configure((*model)->config(), cs.k, cs.zoom);
    ASSERT_TRUE(sh) << sh.error().message;
    const int r = sh->map_size();
    const std::size_t plane = static_cast<std::size_t>(r) * r;
    torch::manual_seed(3);
    const torch::Tensor x = torch::randn({1, 3, r, r});
    const torch::Tensor want = training::shift_ensemble(*ref, x, cs.k).contiguous();
    ASSERT_EQ(want.size(3), r);
    std::vector<float> in(x.data_ptr<float>(), x.data_ptr<float>() + 3 * plane);
    sh->run(**model, in.data());
    const float* got = sh->output();
    const Diff rgb = compare(got, want.slice(1, 0, 3));
    EXPECT_LT(rgb.rel_l2, 2e-5) << "k " << cs.k << " zoom " << cs.zoom;
    // Masks compared as probabilities (the logits of saturated means are ill-conditioned).
    const torch::Tensor want_p = want.slice(1, 3, 5).sigmoid().contiguous();
    const float* wp = want_p.data_ptr<float>();
    double max_p = 0;
    for (std::size_t i = 0; i < 2 * plane; ++i) {
      const double g = 1.0 / (1.0 + std::exp(-static_cast<double>(got[3 * plane + i])));
      max_p = std::max(max_p, std::fabs(g - wp[i]));
    }
    EXPECT_LT(max_p, 1e-5) << "k " << cs.k << " zoom " << cs.zoom;
    std::printf("k %d zoom %.2f (map %d, batch %d): rgb rel L2 %.3g, mask max |dp| %.3g\n", cs.k,
                cs.zoom, r, sh->batch(), rgb.rel_l2, max_p);
  }
  const std::size_t plane = 64 * 64;
  torch::manual_seed(3);
  const torch::Tensor x = torch::randn({1, 3, 64, 64});
  // The ensemble is not the plain MAE (else the comparisons above would prove little).
  {
    auto sh = component::MaeShifts::configure((*model)->config(), 2);
    ASSERT_TRUE(sh);
    std::vector<float> in(x.data_ptr<float>(), x.data_ptr<float>() + 3 * plane);
    sh->run(**model, in.data());
    const torch::Tensor plain = ref->forward(x).contiguous();
    const Diff d = compare(sh->output(), plain.slice(1, 0, 3));
    EXPECT_GT(d.rel_l2, 1e-3) << "the ensemble equals the plain MAE: the test is void";
  }
  std::filesystem::remove_all(dir);
}

INSTANTIATE_TEST_SUITE_P(Isas, MaeGoldenTest,
                         ::testing::Values(kernels::Isa::kScalar, kernels::Isa::kAvx2,
                                           kernels::Isa::kAvx512),
                         [](const auto& param_info) {
                           return std::string(kernels::to_string(param_info.param));
                         });

}  // namespace
}  // namespace anomnovic
