// cli.hpp: subcommands of the `anomnovic` executable, and the runtime options they share.
#pragma once

#include <CLI/CLI.hpp>
#include <memory>
#include <string>

#include "anomnovic/kernels/cpu_features.hpp"
#include "anomnovic/runtime/status.hpp"
#include "anomnovic/runtime/worker_pool.hpp"

namespace anomnovic::component {

// --isa, --threads, --cpus, --placement: how a graph runs on this machine.
struct RuntimeOptions {
  std::string isa;  // empty: $ANOMNOVIC_ISA or the best the CPU has
  int threads = 1;
  std::string cpus;  // "0,1" / "0-1"; empty: no pinning
  std::string placement = "dynamic";
};
void add_runtime_options(CLI::App* app, RuntimeOptions* options);

struct ResolvedRuntime {
  kernels::Isa isa = kernels::Isa::kScalar;
  runtime::Placement placement = runtime::Placement::kDynamic;
  std::unique_ptr<runtime::WorkerPool> pool;
};
runtime::Expected<ResolvedRuntime> resolve_runtime(const RuntimeOptions& options);

// The directory of the running executable (from /proc/self/exe; "." if unknown): where the
// sibling tools anomnovic-bench and anomnovic-train are installed.
std::string executable_dir();

// `anomnovic infer mae`: registers the subcommand; the callback sets *exit_code.
void add_infer_commands(CLI::App* app, int* exit_code);
// `anomnovic infer tower` (CLIP image tower, infer_tower.cpp): added under `infer`.
void add_infer_tower_command(CLI::App* infer, int* exit_code);
// `anomnovic infer decoder` (NOVIC token decoder on embeddings, infer_decoder.cpp): under `infer`.
void add_infer_decoder_command(CLI::App* infer, int* exit_code);
// `anomnovic infer classifier` (whole image -> top nouns, infer_classifier.cpp): under `infer`.
void add_infer_classifier_command(CLI::App* infer, int* exit_code);

// `anomnovic eval` (COCO bbox AP, see eval_command.hpp): registers the subcommand.
void add_eval_command(CLI::App* app, int* exit_code);

}  // namespace anomnovic::component
