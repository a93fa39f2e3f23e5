// json_schema.hpp: validates a JSON file against a JSON Schema (draft 2020-12) with python3
// jsonschema (Debian python3-jsonschema), for the bench report tests.
#pragma once

#include <fstream>
#include <string>

#include "run_command.hpp"

namespace anomnovic::testing {

// Writes work_dir/validate.py and runs it; exit code 0 and "valid" when the schema itself is
// valid and json_path conforms, else non-zero with jsonschema's message.
inline RunResult validate_json_schema(const std::string& work_dir, const std::string& schema_path,
                                      const std::string& json_path) {
  const std::string py = work_dir + "/validate.py";
  std::ofstream(py) << "import json, sys, jsonschema\n"
                       "schema = json.load(open(sys.argv[1]))\n"
                       "jsonschema.Draft202012Validator.check_schema(schema)\n"
                       "jsonschema.validate(json.load(open(sys.argv[2])), schema,\n"
                       "                    cls=jsonschema.Draft202012Validator)\n"
                       "print('valid')\n";
  return run_command("/usr/bin/python3 " + py + " " + schema_path + " " + json_path);
}

}  // namespace anomnovic::testing
