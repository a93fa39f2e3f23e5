// torch_baseline.hpp: what the libtorch baselines of `bench mae` and `bench pipeline` share:
// the runtime MAE config as training::MaeConfig, copying a model directory's safetensors into
// a TorchMae, and the restart that gives libtorch its best threading environment.
#pragma once

#include <string>

#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/status.hpp"

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
#include "anomnovic/training/torch_mae.hpp"
#endif

namespace anomnovic::bench {

#ifdef ANOMNOVIC_BENCH_WITH_TORCH
training::MaeConfig to_torch_config(const runtime::MaeConfig& c);
// Copies every tensor of dir/model.safetensors into the module's parameter of that name.
runtime::Result load_into_torch(training::TorchMae& m, const std::string& dir);
#endif

// libtorch's best configuration here (perf.md §2.1): passive OpenMP waits and an OpenBLAS pool
// of `threads`. Both are read when the libraries load, before main, so when they are not set
// this restarts the process (/proc/self/exe `name` argv[1..]) with them; returns only when
// nothing needed changing or the restart failed (then it says so on stderr). Also prints a
// note when OPENBLAS_CORETYPE pins OpenBLAS's kernels. No-op without libtorch.
void reexec_with_torch_env(const char* name, int threads, int argc, char** argv);

}  // namespace anomnovic::bench
