// novic_checkpoint.hpp: what the converter tests (test_novic_convert, test_novic_convert_spm)
// share: the NOVIC-format checkpoint of shared/fixtures/novic-decoder, JSON reading and shell
// quoting of the paths they pass to python.
#pragma once

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

namespace anomnovic::testing {

// The fixture's checkpoint: the one file under FIXTURE_DIR/ovod_*/ ending in .model or .train;
// "" if there is none.
inline std::string fixture_checkpoint(const std::string& fixture_dir) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(fixture_dir)) return "";
  for (const auto& d : fs::directory_iterator(fixture_dir)) {
    if (!d.is_directory() || d.path().filename().string().rfind("ovod_", 0) != 0) continue;
    for (const auto& f : fs::directory_iterator(d.path())) {
      const std::string ext = f.path().extension().string();
      if (ext == ".model" || ext == ".train") return f.path().string();
    }
  }
  return "";
}

inline nlohmann::json read_json(const std::string& path) {
  std::ifstream in(path);
  return nlohmann::json::parse(in);
}

// Single-quoted for the shell (the test paths contain no quote).
inline std::string quote(const std::string& s) { return "'" + s + "'"; }

}  // namespace anomnovic::testing
