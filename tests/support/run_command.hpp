// run_command.hpp: runs a shell command line for the CLI tests and returns its exit code and
// its stdout and stderr together.
#pragma once

#include <sys/wait.h>

#include <cstdio>
#include <string>

namespace anomnovic::testing {

struct RunResult {
  int exit_code;       // -1 if the command could not be started or did not exit normally
  std::string output;  // stdout and stderr, interleaved
};

inline RunResult run_command(const std::string& command_line) {
  const std::string cmd = command_line + " 2>&1";
  FILE* p = popen(cmd.c_str(), "r");
  std::string out;
  char buf[512];
  while (p != nullptr && std::fgets(buf, sizeof(buf), p) != nullptr) out += buf;
  const int status = p != nullptr ? pclose(p) : -1;
  return {status != -1 && WIFEXITED(status) ? WEXITSTATUS(status) : -1, out};
}

}  // namespace anomnovic::testing
