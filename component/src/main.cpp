// main.cpp: the `anomnovic` executable. Subcommands in the style of well-known tool CLIs.
// `anomnovic bench ...` runs the `anomnovic-bench` executable installed beside this one
// (it links the comparison libraries: OpenBLAS, Eigen, libtorch; the runtime never does).
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/detect_command.hpp"
#ifdef ANOMNOVIC_HAVE_DDS
#include "anomnovic/component/dds_commands.hpp"
#endif

namespace {

int exec_bench(int argc, char** argv, int bench_index) {
  const std::string exe = anomnovic::component::executable_dir() + "/anomnovic-bench";
  std::vector<char*> args;
  args.push_back(const_cast<char*>(exe.c_str()));
  for (int i = bench_index + 1; i < argc; ++i) args.push_back(argv[i]);
  args.push_back(nullptr);
  execv(exe.c_str(), args.data());
  std::fprintf(stderr, "anomnovic bench: cannot run %s: %s (build with ANOMNOVIC_BUILD_BENCH=ON)\n",
               exe.c_str(), std::strerror(errno));
  return 127;
}

}  // namespace

int main(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    if (argv[i][0] == '-') continue;
    if (std::strcmp(argv[i], "bench") == 0) return exec_bench(argc, argv, i);
    break;
  }
  CLI::App app{"AnomNOVIC-RT: real-time, prompt-free open-vocabulary object recognition"};
  app.require_subcommand(1);
  int exit_code = 0;
  anomnovic::component::add_infer_commands(&app, &exit_code);
  anomnovic::component::add_eval_command(&app, &exit_code);
  anomnovic::component::add_detect_command(&app, &exit_code);
#ifdef ANOMNOVIC_HAVE_DDS
  anomnovic::component::add_dds_commands(&app, &exit_code);  // run, play, echo, demo
#endif
  app.add_subcommand("bench", "Benchmarks (runs anomnovic-bench): kernels, mae");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  return exit_code;
}
