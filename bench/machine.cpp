#include "machine.hpp"

#include <unistd.h>

#include <cstdlib>
#include <fstream>
#include <thread>

namespace anomnovic::bench {

std::string cpu_model() {
  std::ifstream in("/proc/cpuinfo");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("model name", 0) == 0) {
      const auto colon = line.find(':');
      if (colon != std::string::npos) return line.substr(colon + 2);
    }
  }
  return "unknown";
}

std::string cpu_governor() {
  std::ifstream in("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor");
  std::string g;
  if (in >> g) return g;
  return "unknown";
}

nlohmann::json machine_facts(const std::string& isa) {
  nlohmann::json j;
  j["cpu_model"] = cpu_model();
  j["cores_online"] = static_cast<int>(sysconf(_SC_NPROCESSORS_ONLN));
  j["governor"] = cpu_governor();
  j["isa"] = isa;
#ifdef NDEBUG
  j["build_type"] = "release";
#else
  j["build_type"] = "debug";
#endif
  j["compiler"] = std::string("g++ ") + __VERSION__;
  for (const char* var : {"OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS",
                          "OMP_WAIT_POLICY", "OMP_NUM_THREADS", "ANOMNOVIC_ISA"}) {
    const char* v = std::getenv(var);
    j["env"][var] = v ? v : "";
  }
  std::ifstream la("/proc/loadavg");
  double l1 = 0;
  if (la >> l1) j["loadavg_1min"] = l1;
  return j;
}

}  // namespace anomnovic::bench
