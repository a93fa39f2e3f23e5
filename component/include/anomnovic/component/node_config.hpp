// node_config.hpp: the DDS component's YAML configuration (`anomnovic run --config FILE`).
// docs/component.md has the table of every field. Every key is optional (defaults below) except
// model.mae; an unknown key, a wrong type or an out-of-range value is an error naming the file,
// the key path (e.g. "localize.table_threshold"), what was expected and what was found.
// Relative paths (model.mae, qos.profiles_file) are taken relative to the config file's folder.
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
  PipelineConfig pipeline;  // model dir, localize thresholds, max detections, CPUs, threads
};

// Parses YAML text; `origin` names the file in messages and gives the folder relative paths
// are resolved against.
runtime::Expected<NodeConfig> parse_node_config(const std::string& yaml_text,
                                                const std::string& origin);
runtime::Expected<NodeConfig> load_node_config(const std::string& path);

}  // namespace anomnovic::component
