#pragma once
// Fast DDS XML QoS profiles of the component (qos/profiles.xml; qos/README.md explains each).
// Call load_profiles() once at configure time, before creating any DDS entity, then create
// entities "with_profile" or fetch QoS with get_*_qos_from_profile(kCameraReader, ...).

#include <array>
#include <string>
#include <string_view>

namespace anomnovic::qos {

// Profile names in profiles.xml.
inline constexpr std::string_view kParticipant = "anomnovic_participant";
inline constexpr std::string_view kParticipantLoopback = "anomnovic_participant_loopback";
inline constexpr std::string_view kCameraReader = "anomnovic_camera_reader";
inline constexpr std::string_view kDetectionsWriter = "anomnovic_detections_writer";
inline constexpr std::string_view kDiagnosticsWriter = "anomnovic_diagnostics_writer";
// DDS Security participant profiles are generated per identity NAME by
// tools/make_dds_security.sh OUTDIR NAME... into OUTDIR/security_profiles.xml, named
// kParticipantSecurePrefix + NAME (UDPv4 loopback only). Not in profiles.xml: they hold paths.
inline constexpr std::string_view kParticipantSecurePrefix = "anomnovic_participant_secure_";

enum class ProfileKind { kParticipantProfile, kDataReaderProfile, kDataWriterProfile };
struct ProfileRef {
  std::string_view name;
  ProfileKind kind;
};
// Every profile load_profiles() requires.
inline constexpr std::array<ProfileRef, 5> kRequiredProfiles = {{
    {kParticipant, ProfileKind::kParticipantProfile},
    {kParticipantLoopback, ProfileKind::kParticipantProfile},
    {kCameraReader, ProfileKind::kDataReaderProfile},
    {kDetectionsWriter, ProfileKind::kDataWriterProfile},
    {kDiagnosticsWriter, ProfileKind::kDataWriterProfile},
}};

// Loads the XML profiles file into Fast DDS's profile manager. First lets the factory load its
// default profiles (FASTRTPS_DEFAULT_PROFILES_FILE etc.; without that, later factory calls
// would re-load them over ours, dds.md P3), then loads `path`, then checks that every profile
// in kRequiredProfiles exists with the right kind. Returns "" on success, else a message that
// names the file and the missing or bad profile. Not for the per-frame path.
[[nodiscard]] std::string load_profiles(const std::string& path);

// Same, checking only `required` (tests use it with a file holding a subset).
template <std::size_t N>
[[nodiscard]] std::string load_profiles(const std::string& path,
                                        const std::array<ProfileRef, N>& required);
[[nodiscard]] std::string load_profiles(const std::string& path, const ProfileRef* required,
                                        std::size_t n_required);

template <std::size_t N>
std::string load_profiles(const std::string& path, const std::array<ProfileRef, N>& required) {
  return load_profiles(path, required.data(), required.size());
}

}  // namespace anomnovic::qos
