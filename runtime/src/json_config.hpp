// json_config.hpp (internal): reading model config.json files with errors that name the file
// and the field, with expected vs got.
#pragma once

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "anomnovic/runtime/status.hpp"

namespace anomnovic::runtime::json_config {

// Parses a JSON object from a file; errors name the file (and line/column for syntax).
Expected<nlohmann::json> read_object(const std::string& path);

// A reader bound to one file; records the first error. Field paths are dotted
// ("encoder.width"). Each getter returns a fallback on error so parsing can finish.
class Reader {
 public:
  Reader(const nlohmann::json& root, std::string file) : root_(root), file_(std::move(file)) {}
  int get_int(const std::string& field, int min_value, int max_value);
  double get_number(const std::string& field, double min_value, double max_value);
  std::string get_string(const std::string& field);
  std::vector<double> get_numbers(const std::string& field, std::size_t count);
  // Fails on any key of `object_field` ("" = root) not in `known`.
  void reject_unknown(const std::string& object_field, const std::vector<std::string>& known);
  void fail(const std::string& field, const std::string& message);
  bool ok() const noexcept { return ok_; }
  const Error& error() const noexcept { return error_; }

 private:
  const nlohmann::json* lookup(const std::string& field);
  const nlohmann::json& root_;
  std::string file_;
  bool ok_ = true;
  Error error_;
};

}  // namespace anomnovic::runtime::json_config
