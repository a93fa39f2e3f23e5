// infer_mae.cpp: `anomnovic infer mae --model DIR --image FILE --out out.npy`.
#include <unistd.h>

#include <cstdio>
#include <cstring>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/runtime/mae.hpp"
#include "anomnovic/runtime/npy.hpp"

namespace anomnovic::component {

using runtime::Expected;
using runtime::Status;

void add_runtime_options(CLI::App* app, RuntimeOptions* o) {
  app->add_option("--isa", o->isa,
                  "Kernel ISA: scalar, avx2, avx512 (default: best, or $ANOMNOVIC_ISA)");
  app->add_option("--threads", o->threads, "Worker threads including the caller")
      ->check(CLI::Range(1, 256));
  app->add_option("--cpus", o->cpus, "Pin workers to these CPUs, e.g. 0,1 or 0-1 (one per thread)");
  app->add_option("--placement", o->placement, "Tile placement: static or dynamic")
      ->check(CLI::IsMember({"static", "dynamic"}));
}

Expected<ResolvedRuntime> resolve_runtime(const RuntimeOptions& o) {
  ResolvedRuntime r;
  const char* isa_error = nullptr;
  if (!kernels::resolve_isa(o.isa, &r.isa, &isa_error)) {
    return runtime::make_error(Status::kUnsupported,
                               std::string("--isa / ANOMNOVIC_ISA: ") + isa_error);
  }
  if (!runtime::parse_placement(o.placement, &r.placement)) {
    return runtime::make_error(Status::kInvalidArgument,
                               "--placement: expected static or dynamic, got " + o.placement);
  }
  runtime::WorkerPoolConfig pc;
  pc.threads = o.threads;
  if (!o.cpus.empty()) {
    if (!runtime::parse_cpu_list(o.cpus, &pc.cpus)) {
      return runtime::make_error(Status::kInvalidArgument,
                                 "--cpus: expected a list like 0,1 or 0-3, got '" + o.cpus + "'");
    }
    pc.pin_caller = true;
  }
  auto pool = runtime::WorkerPool::create(pc);
  if (!pool) return pool.error();
  r.pool = std::move(*pool);
  return r;
}

namespace {

struct InferMaeArgs {
  std::string model;
  std::string image;
  std::string out;
  RuntimeOptions rt;
};

int infer_mae(const InferMaeArgs& a) {
  auto rt = resolve_runtime(a.rt);
  if (!rt) {
    std::fprintf(stderr, "anomnovic infer mae: %s\n", rt.error().message.c_str());
    return 2;
  }
  runtime::MaeOptions mo;
  mo.isa = rt->isa;
  mo.placement = rt->placement;
  auto model = runtime::MaeModel::load(a.model, *rt->pool, mo);
  if (!model) {
    std::fprintf(stderr, "anomnovic infer mae: %s\n", model.error().message.c_str());
    return 1;
  }
  auto image = read_rgb(a.image);
  if (!image) {
    std::fprintf(stderr, "anomnovic infer mae: %s\n", image.error().message.c_str());
    return 1;
  }
  const runtime::MaeConfig& c = (*model)->config();
  if (c.in_channels != 3) {
    std::fprintf(stderr, "anomnovic infer mae: %s/config.json: in_channels is %d, images give 3\n",
                 a.model.c_str(), c.in_channels);
    return 1;
  }
  to_normalized_chw(*image, c.image_size, c.input_mean, c.input_std, (*model)->input());
  (*model)->run(1);
  const std::int64_t shape[3] = {c.out_channels, c.image_size, c.image_size};
  if (auto r = runtime::write_npy_f32(a.out, shape, (*model)->output()); !r) {
    std::fprintf(stderr, "anomnovic infer mae: %s\n", r.error().message.c_str());
    return 1;
  }
  std::fprintf(stderr, "wrote %s: float32 [%d, %d, %d] (isa %s, %d threads)\n", a.out.c_str(),
               c.out_channels, c.image_size, c.image_size, kernels::to_string(rt->isa),
               rt->pool->size());
  return 0;
}

}  // namespace

void add_infer_commands(CLI::App* app, int* exit_code) {
  CLI::App* infer = app->add_subcommand("infer", "Run one model on one input, write raw outputs");
  infer->require_subcommand(1);
  auto args = std::make_shared<InferMaeArgs>();
  CLI::App* mae = infer->add_subcommand(
      "mae", "Workspace MAE: image -> decoder output after unpatchify, float32 [C,H,W] .npy");
  mae->add_option("--model", args->model, "Model directory (config.json + model.safetensors)")
      ->required();
  mae->add_option("--image", args->image, "Input image (PNG, JPEG, ...)")->required();
  mae->add_option("--out", args->out, "Output .npy file")->required();
  add_runtime_options(mae, &args->rt);
  mae->callback([args, exit_code] { *exit_code = infer_mae(*args); });
  add_infer_tower_command(infer, exit_code);
  add_infer_decoder_command(infer, exit_code);
  add_infer_classifier_command(infer, exit_code);
}

std::string executable_dir() {
  char buf[4096];
  const ssize_t n = readlink("/proc/self/exe", buf, sizeof(buf) - 1);
  if (n <= 0) return ".";
  buf[n] = '\0';
  const std::string path(buf);
  const std::size_t slash = path.rfind('/');
  return slash == std::string::npos ? "." : path.substr(0, slash);
}

}  // namespace anomnovic::component
