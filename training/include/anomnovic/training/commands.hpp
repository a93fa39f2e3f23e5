// commands.hpp: the subcommands of `anomnovic-train`. Each parses its own arguments (argv[0] is
// the subcommand name) with CLI11 and returns the process exit code: 0 ok, 1 a runtime or input
// error (reported on stderr, naming the file / field), 2 bad arguments.
#pragma once

namespace anomnovic::training {

// `anomnovic-train workspace ...`: the synthetic workspace renderer (docs/workspace.md).
int workspace_main(int argc, char** argv);

// `anomnovic-train localize ...`: tune a trained MAE's localization thresholds on a validation
// set (localize_command.cpp, docs/localization.md).
int localize_main(int argc, char** argv);

// `anomnovic-train mae ...`: MAE training with object pasting (docs/training.md). Only with
// libtorch (ANOMNOVIC_TRAIN_WITH_TORCH).
int mae_main(int argc, char** argv);

// `anomnovic-train classifier ...` / `classifier-eval ...`: the demo NOVIC classifier
// (classifier_train.hpp, docs/training.md). Only with libtorch.
int classifier_main(int argc, char** argv);
int classifier_eval_main(int argc, char** argv);

}  // namespace anomnovic::training
