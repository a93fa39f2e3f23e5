// node_config.hpp: the DDS component's YAML configuration (`anomnovic run --config FILE`).
// docs/component.md has the table of every field. Every key is optional (defaults below) except
// model.mae; an unknown key, a wrong type or an out-of-range value is an error naming the file,
// the key path (e.g. "localize.table_threshold"), what was expected and what was found.
// Relative paths (model.mae, qos.profiles_file, security.*) are taken relative to the config
// file's folder.
#pragma once

#include <string>

#include "anomnovic/component/pipeline.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

struct NodeConfig {
  int domain_id = 0;
  // ROS topic names (mapped to DDS with ros_topic_to_dds: "/a/b" -> "rt/a/b").
  std::string image_topic = "/camera/image_raw";
  std::string detections_topic = "/anomnovic/detections";
  std::string anomaly_topic = "/anomnovic/anomaly_detections";
  std::string diagnostics_topic = "/diagnostics";
  // Fast DDS XML profiles: the file (empty: the profiles.xml this build was made with) and the
  // profile names to use from it.
  std::string qos_profiles_file;
  std::string participant_profile = "anomnovic_participant";
  std::string camera_reader_profile = "anomnovic_camera_reader";
  std::string detections_writer_profile = "anomnovic_detections_writer";
  std::string diagnostics_writer_profile = "anomnovic_diagnostics_writer";
  // Health: STALE when no frame arrived for stale_after_s; DEGRADED when more than
  // degraded_loss_fraction of the frames received in the last period were dropped or rejected.
  double stale_after_s = 2.0;
  double degraded_loss_fraction = 0.5;
  double diagnostics_period_s = 1.0;
  // Latency budget: DEGRADED while the p99 of the receive->published latency of the last
  // latency_window processed frames exceeds latency_budget_ms (0: off); OK again once it is back
  // within (latency_budget.hpp has the exact rule).
  double latency_budget_ms = 0.0;
  int latency_window = 100;
  PipelineConfig pipeline;  // model dir, localize thresholds, max detections, CPUs, threads
  // DDS Security (builtin PKI-DH authentication, Access-Permissions, AES-GCM-GMAC crypto) added
  // to the participant profile's QoS. Off when every field is empty; otherwise every field but
  // permissions_ca (default: identity_ca) is required and every file must exist (PEM
  // certificates/key, S/MIME-signed governance and permissions, e.g. from
  // tools/make_dds_security.sh).
  struct Security {
    std::string identity_ca;     // CA certificate that signed the peers' identities
    std::string certificate;     // this participant's identity certificate
    std::string private_key;     // its private key
    std::string permissions_ca;  // CA that signed governance and permissions
    std::string governance;      // signed governance document (.p7s)
    std::string permissions;     // signed permissions document (.p7s)
    bool enabled() const noexcept {
      return !identity_ca.empty() || !certificate.empty() || !private_key.empty() ||
             !permissions_ca.empty() || !governance.empty() || !permissions.empty();
    }
  } security;
};

// Checks a security section: "" when it is off or complete with every file present, otherwise
// a message naming the field ("security.certificate: ...") and the file.
std::string check_security_config(const NodeConfig::Security& s);

// Parses YAML text; `origin` names the file in messages and gives the folder relative paths
// are resolved against.
runtime::Expected<NodeConfig> parse_node_config(const std::string& yaml_text,
                                                const std::string& origin);
runtime::Expected<NodeConfig> load_node_config(const std::string& path);

}  // namespace anomnovic::component
