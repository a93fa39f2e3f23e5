// checkpoint.hpp: the OUT/checkpoint directory both training commands (mae, classifier) write
// and resume from: libtorch archives written by the caller, plus state.json.
#pragma once

#include <torch/torch.h>

#include <filesystem>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <utility>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::training {

// Writes OUT/checkpoint.tmp (write_archives(dir) saves the .pt files into dir; a libtorch error
// it throws is reported naming the directory), then state.json, then replaces OUT/checkpoint
// with it, so an interrupted save leaves the previous checkpoint intact.
inline runtime::Result write_checkpoint_dir(
    const std::string& out_dir, const nlohmann::json& state,
    const std::function<void(const std::filesystem::path&)>& write_archives) {
  namespace fs = std::filesystem;
  using runtime::make_error;
  using runtime::Status;
  const fs::path dir = fs::path(out_dir) / "checkpoint", tmp = fs::path(out_dir) / "checkpoint.tmp";
  std::error_code ec;
  fs::remove_all(tmp, ec);
  fs::create_directories(tmp, ec);
  if (ec) return make_error(Status::kIoError, tmp.string() + ": " + ec.message());
  try {
    write_archives(tmp);
  } catch (const std::exception& e) {
    return make_error(Status::kIoError, tmp.string() + ": cannot save checkpoint: " + e.what());
  }
  std::ofstream((tmp / "state.json").string()) << state.dump(2) << "\n";
  fs::remove_all(dir, ec);
  fs::rename(tmp, dir, ec);
  if (ec) return make_error(Status::kIoError, dir.string() + ": " + ec.message());
  return {};
}

// Reads OUT/checkpoint/state.json and checks that each (key, value) of must_match is what the
// checkpoint recorded (a resumed run must train the same model the same way). Errors name
// state.json: missing, not JSON, or the first differing key with both values.
inline runtime::Expected<nlohmann::json> read_checkpoint_state(
    const std::string& out_dir,
    const std::vector<std::pair<const char*, nlohmann::json>>& must_match) {
  using runtime::make_error;
  using runtime::Status;
  const std::filesystem::path sp = std::filesystem::path(out_dir) / "checkpoint" / "state.json";
  std::ifstream in(sp.string());
  if (!in) return make_error(Status::kNotFound, sp.string() + ": no checkpoint to resume from");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const std::exception& e) {
    return make_error(Status::kParseError, sp.string() + ": " + e.what());
  }
  for (const auto& [k, mine] : must_match) {
    if (j.value(k, nlohmann::json()) != mine) {
      return make_error(Status::kInvalidArgument, sp.string() + ": checkpoint " + k + " " +
                                                      j.value(k, nlohmann::json()).dump() +
                                                      " differs from the requested " + mine.dump());
    }
  }
  return j;
}

}  // namespace anomnovic::training
