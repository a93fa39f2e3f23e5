// machine.hpp: facts about this machine recorded with every bench result.
#pragma once

#include <nlohmann/json.hpp>
#include <string>

namespace anomnovic::bench {

std::string cpu_model();
std::string cpu_governor();  // "unknown" where not readable
// cpu model, cores, governor, build type, compiler, selected ISA, environment knobs that
// change peers' speed (OPENBLAS_CORETYPE, OMP_WAIT_POLICY, ...), foreign load (loadavg).
nlohmann::json machine_facts(const std::string& isa);

}  // namespace anomnovic::bench
