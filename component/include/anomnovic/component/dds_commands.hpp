// dds_commands.hpp: `anomnovic run`, `play`, `echo`, `demo` (built with ANOMNOVIC_WITH_DDS;
// docs/component.md).
#pragma once

#include <CLI/CLI.hpp>

namespace anomnovic::component {

// Registers the four subcommands; their callbacks set *exit_code.
void add_dds_commands(CLI::App* app, int* exit_code);

}  // namespace anomnovic::component
