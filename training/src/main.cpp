// anomnovic-train: dataset generation and MAE training (see docs/workspace.md, docs/training.md).
#include <cstdio>
#include <cstring>
#include <string>

#include "anomnovic/training/commands.hpp"

namespace {

void usage(std::FILE* out) {
  std::fputs(
      "usage: anomnovic-train <command> [options]   (anomnovic-train <command> --help)\n"
      "  workspace   render synthetic workspace images, table masks and test scenes with COCO GT\n"
      "  mae         train the workspace MAE with object pasting (needs libtorch)\n"
      "  localize    tune a trained MAE's localization thresholds on a validation set\n"
      "  classifier  train the demo NOVIC classifier (tower + decoder) on object crops\n"
      "  classifier-eval  top-1/top-5 of a trained classifier through the runtime\n",
      out);
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    usage(stderr);
    return 2;
  }
  const std::string cmd = argv[1];
  if (cmd == "-h" || cmd == "--help") {
    usage(stdout);
    return 0;
  }
  if (cmd == "workspace") return anomnovic::training::workspace_main(argc - 1, argv + 1);
  if (cmd == "localize") return anomnovic::training::localize_main(argc - 1, argv + 1);
  if (cmd == "mae") {
#ifdef ANOMNOVIC_TRAIN_WITH_TORCH
    return anomnovic::training::mae_main(argc - 1, argv + 1);
#else
    std::fputs("anomnovic-train mae: this build has no libtorch (ANOMNOVIC_WITH_TORCH=OFF)\n",
               stderr);
    return 1;
#endif
  }
  if (cmd == "classifier" || cmd == "classifier-eval") {
#ifdef ANOMNOVIC_TRAIN_WITH_TORCH
    return cmd == "classifier" ? anomnovic::training::classifier_main(argc - 1, argv + 1)
                               : anomnovic::training::classifier_eval_main(argc - 1, argv + 1);
#else
    std::fprintf(stderr,
                 "anomnovic-train %s: this build has no libtorch (ANOMNOVIC_WITH_TORCH=OFF)\n",
                 cmd.c_str());
    return 1;
#endif
  }
  std::fprintf(stderr, "anomnovic-train: unknown command '%s'\n", cmd.c_str());
  usage(stderr);
  return 2;
}
