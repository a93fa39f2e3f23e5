#include "anomnovic/qos/qos.hpp"

#include <fastrtps/attributes/ParticipantAttributes.h>
#include <fastrtps/attributes/PublisherAttributes.h>
#include <fastrtps/attributes/SubscriberAttributes.h>
#include <fastrtps/xmlparser/XMLProfileManager.h>

#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fstream>

namespace anomnovic::qos {

namespace xml = eprosima::fastrtps::xmlparser;

namespace {

const char* kind_name(ProfileKind kind) {
  switch (kind) {
    case ProfileKind::kParticipantProfile:
      return "participant";
    case ProfileKind::kDataReaderProfile:
      return "data_reader";
    case ProfileKind::kDataWriterProfile:
      return "data_writer";
  }
  return "?";
}

bool has_profile(const ProfileRef& ref) {
  const std::string name(ref.name);
  switch (ref.kind) {
    case ProfileKind::kParticipantProfile: {
      eprosima::fastrtps::ParticipantAttributes attr;
      return xml::XMLProfileManager::fillParticipantAttributes(name, attr, false) ==
             xml::XMLP_ret::XML_OK;
    }
    case ProfileKind::kDataReaderProfile: {
      eprosima::fastrtps::SubscriberAttributes attr;
      return xml::XMLProfileManager::fillSubscriberAttributes(name, attr, false) ==
             xml::XMLP_ret::XML_OK;
    }
    case ProfileKind::kDataWriterProfile: {
      eprosima::fastrtps::PublisherAttributes attr;
      return xml::XMLProfileManager::fillPublisherAttributes(name, attr, false) ==
             xml::XMLP_ret::XML_OK;
    }
  }
  return false;
}

}  // namespace

std::string load_profiles(const std::string& path) {
  return load_profiles(path, kRequiredProfiles);
}

std::string load_profiles(const std::string& path, const ProfileRef* required,
                          std::size_t n_required) {
  if (path.empty()) return "QoS profiles: no file given";
  {
    std::ifstream probe(path);
    if (!probe) return "QoS profiles '" + path + "': cannot open the file";
  }
  auto* factory = eprosima::fastdds::dds::DomainParticipantFactory::get_instance();
  if (factory->load_profiles() != eprosima::fastrtps::types::ReturnCode_t::RETCODE_OK) {
    return "QoS profiles: Fast DDS failed to load its default profiles file "
           "(FASTRTPS_DEFAULT_PROFILES_FILE or DEFAULT_FASTRTPS_PROFILES.xml)";
  }
  if (factory->load_XML_profiles_file(path) !=
      eprosima::fastrtps::types::ReturnCode_t::RETCODE_OK) {
    return "QoS profiles '" + path + "': Fast DDS rejected the XML (see its log above)";
  }
  for (std::size_t i = 0; i < n_required; ++i) {
    if (!has_profile(required[i])) {
      return "QoS profiles '" + path + "': no " + kind_name(required[i].kind) + " profile '" +
             std::string(required[i].name) + "'";
    }
  }
  return {};
}

}  // namespace anomnovic::qos
