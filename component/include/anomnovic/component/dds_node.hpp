// dds_node.hpp: the DDS component. sensor_msgs/Image in (ROS 2 names and QoS, Fast DDS) ->
// frame check -> keep-latest slot -> one processing thread running the Pipeline ->
// vision_msgs/Detection2DArray + anomnovic_msgs/AnomalyDetections out, diagnostic_msgs/
// DiagnosticArray at 1 Hz. Class-agnostic for now (class_id "object").
//
//   auto node = DetectorNode::configure(config);    // model, pipeline, DDS participant, writers
//   node->activate();                               // camera reader + threads: frames flow
//   ...                                             // until SIGINT / SIGTERM
//   node->deactivate();                             // reader gone, threads joined
//
// Threads: Fast DDS's listener thread takes each frame into a free slot and checks it (bad
// frames are counted by reason and dropped); the processing thread (pinned to cpus[0] when
// cpus are given; MAE workers on the rest) takes the newest slot: a frame that arrives while
// another is processed replaces the waiting one, which is counted as dropped. The processing
// thread allocates nothing per frame. It hands each result through a preallocated ring to the
// publisher thread, which serializes it straight from that buffer into both topics (Fast DDS
// 2.9's reliable writer allocates inside write(), so writes are kept off the processing
// thread). The diagnostics thread builds its message once a period.
#pragma once

#include <array>
#include <atomic>
#include <cstdint>
#include <memory>

#include "anomnovic/component/node_config.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

enum class HealthState : std::uint8_t { kOk = 0, kDegraded = 1, kStale = 2 };
const char* to_string(HealthState s) noexcept;

struct NodeCounters {
  std::uint64_t frames_in = 0;         // valid samples taken from the camera reader
  std::uint64_t frames_processed = 0;  // went through the pipeline (then handed to the writers)
  std::uint64_t frames_dropped = 0;    // replaced in the slot by a newer frame (keep-latest)
  std::array<std::uint64_t, kFrameRejectReasons> rejected{};  // by FrameReject (index 0 unused)
  std::uint64_t publish_errors = 0;  // a failed DataWriter::write, or the writer ring full
  std::uint64_t rejected_total() const noexcept;
};

struct LatencySummary {  // over the last up to 1024 processed frames, milliseconds
  int samples = 0;
  float p50_ms = 0.0f;  // receive -> published
  float p99_ms = 0.0f;
  float mae_p50_ms = 0.0f;
};

// Observer called on the processing thread after each processed frame, once its result is
// handed to the publisher (tests, embedding): must not block or allocate. `dets` is valid only
// during the call.
struct FrameObserver {
  void (*fn)(void* ctx, const Detections& dets, std::int32_t stamp_sec,
             std::uint32_t stamp_nanosec) noexcept = nullptr;
  void* ctx = nullptr;
};

class DetectorNode {
 public:
  // Loads the QoS profiles and the model, plans the pipeline, creates the participant, topics
  // and writers. Errors name the config field / file / profile.
  static runtime::Expected<std::unique_ptr<DetectorNode>> configure(const NodeConfig& config,
                                                                    FrameObserver observer = {});
  ~DetectorNode();
  DetectorNode(const DetectorNode&) = delete;
  DetectorNode& operator=(const DetectorNode&) = delete;

  runtime::Result activate();  // creates the camera reader, starts the threads
  void deactivate() noexcept;  // deletes the reader, stops and joins the threads; idempotent
  bool active() const noexcept;

  NodeCounters counters() const noexcept;
  LatencySummary latency() const;  // allocates (a copy of the ring)
  HealthState health() const noexcept;
  const Pipeline& pipeline() const noexcept;
  const NodeConfig& config() const noexcept;

  struct Impl;

 private:
  explicit DetectorNode(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// The profiles file this build was made with (qos/profiles.xml of the source tree).
const char* default_qos_profiles_file() noexcept;

}  // namespace anomnovic::component
