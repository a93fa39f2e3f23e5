// torch_baseline.cpp: see torch_baseline.hpp.
#include "torch_baseline.hpp"

#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <vector>

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include <torch/torch.h>

#include "anomnovic/runtime/safetensors.hpp"
#endif

namespace anomnovic::bench {

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
training::MaeConfig to_torch_config(const runtime::MaeConfig& c) {
  training::MaeConfig t;
  t.image_size = c.image_size;
  t.patch_size = c.patch_size;
  t.in_channels = c.in_channels;
  t.out_channels = c.out_channels;
  t.enc_width = c.enc_width;
  t.enc_depth = c.enc_depth;
  t.enc_heads = c.enc_heads;
  t.dec_width = c.dec_width;
  t.dec_depth = c.dec_depth;
  t.dec_heads = c.dec_heads;
  t.mlp_ratio = c.mlp_ratio;
  t.layer_norm_eps = c.layer_norm_eps;
  t.input_mean = c.input_mean;
  t.input_std = c.input_std;
  return t;
}

runtime::Result load_into_torch(training::TorchMae& m, const std::string& dir) {
  auto st = runtime::SafeTensors::open(dir + "/model.safetensors");
  if (!st) return st.error();
  torch::NoGradGuard no_grad;
  for (auto& item : m.named_parameters(true)) {
    const runtime::TensorInfo* t = st->find(item.key());
    if (t == nullptr) {
      return runtime::make_error(runtime::Status::kNotFound,
                                 dir + "/model.safetensors: no tensor '" + item.key() + "'");
    }
    torch::Tensor dst = item.value();
    if (t->numel() != dst.numel()) {
      return runtime::make_error(runtime::Status::kShapeMismatch,
                                 "tensor '" + item.key() + "': element count differs");
    }
    if (auto r = st->read_f32(*t, dst.data_ptr<float>()); !r) return r;
  }
  return {};
}
#endif

void reexec_with_torch_env(const char* name, int threads, int argc, char** argv) {
#ifdef ANOMNOVIC_BENCH_WITH_TORCH
  const std::string want_threads = std::to_string(threads);
  const char* wait = std::getenv("OMP_WAIT_POLICY");
  const char* ob = std::getenv("OPENBLAS_NUM_THREADS");
  if (wait == nullptr || ob == nullptr || want_threads != ob) {
    setenv("OMP_WAIT_POLICY", wait ? wait : "PASSIVE", 1);
    setenv("OPENBLAS_NUM_THREADS", want_threads.c_str(), 1);
    std::vector<char*> args;
    std::string self = "/proc/self/exe";
    std::string bench = name;
    args.push_back(const_cast<char*>(self.c_str()));
    args.push_back(const_cast<char*>(bench.c_str()));
    for (int i = 1; i < argc; ++i) args.push_back(argv[i]);
    args.push_back(nullptr);
    execv(self.c_str(), args.data());
    std::fprintf(stderr, "anomnovic bench %s: re-exec failed, continuing as is\n", name);
  }
  if (std::getenv("OPENBLAS_CORETYPE") != nullptr) {
    std::printf(
        "note: OPENBLAS_CORETYPE=%s forces OpenBLAS (libtorch's BLAS) to those kernels; "
        "unset OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE for its AVX-512 path\n",
        std::getenv("OPENBLAS_CORETYPE"));
  }
#else
  (void)name;
  (void)threads;
  (void)argc;
  (void)argv;
#endif
}

}  // namespace anomnovic::bench
