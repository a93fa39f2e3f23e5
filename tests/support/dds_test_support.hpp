// dds_test_support.hpp: shared by the Fast DDS loopback tests (tests/dds/).
#pragma once

#include <fastrtps/attributes/LibrarySettingsAttributes.h>
#include <fastrtps/xmlparser/XMLProfileManager.h>

#include <chrono>
#include <string>
#include <thread>

#include "anomnovic/qos/qos.hpp"

namespace anomnovic::testing {

// Loads the XML profiles once per process and turns intraprocess delivery off, so that two
// participants of one process exchange samples over the transport. Returns load_profiles()'s
// message ("" on success) of the first call.
inline const std::string& load_dds_profiles_once(const std::string& path) {
  static const std::string error = [&path] {
    std::string e = qos::load_profiles(path);
    eprosima::fastrtps::LibrarySettingsAttributes lib;
    lib.intraprocess_delivery = eprosima::fastrtps::INTRAPROCESS_OFF;
    eprosima::fastrtps::xmlparser::XMLProfileManager::library_settings(lib);
    return e;
  }();
  return error;
}

// Polls pred every 5 ms until it holds or the timeout passes; returns its last value.
template <class Pred>
bool wait_until(Pred pred, std::chrono::steady_clock::duration timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < end) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  return pred();
}

}  // namespace anomnovic::testing
