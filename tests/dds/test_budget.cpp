// The component's latency budget (health.latency_budget_ms / health.latency_window,
// latency_budget.hpp) on real Fast DDS over UDP loopback (intraprocess delivery off): a budget far
// below any real receive->published latency makes health() DEGRADED and the diagnostics say so
// (level 1, message "DEGRADED: latency p99 ... > budget ...", over_budget "true"); a huge budget
// keeps it OK with over_budget "false". Plus the YAML keys and their range errors. Domain 224;
// every topic name carries the process id. Every wait is bounded.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <filesystem>
#include <string>
#include <thread>

#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/component/node_config.hpp"
#include "anomnovic/component/ros_qos.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "dds_test_support.hpp"
#include "diagnostic_msgs/msg/DiagnosticArrayPubSubTypes.h"
#include "random_mae.hpp"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "test_frames.hpp"

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;
using namespace anomnovic;
using component::DetectorNode;
using component::HealthState;

constexpr int kDomain = 224;

std::string topic_name(const std::string& what) {
  return "/anomnovic_budget_" + std::to_string(getpid()) + "/" + what;
}

struct Peer {
  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Subscriber* subscriber = nullptr;
  dds::DataWriter* camera = nullptr;
  dds::DataReader* diagnostics = nullptr;

  Peer() {
    participant = dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
        kDomain, std::string(qos::kParticipantLoopback));
    if (participant == nullptr) return;
    publisher = participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
    subscriber = participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
    dds::Topic* it = topic(topic_name("image"), new sensor_msgs::msg::ImagePubSubType());
    dds::Topic* gt =
        topic(topic_name("diagnostics"), new diagnostic_msgs::msg::DiagnosticArrayPubSubType());
    camera = publisher->create_datawriter(it, component::ros_sensor_data_writer_qos(*publisher));
    diagnostics =
        subscriber->create_datareader(gt, component::ros_default_reader_qos(*subscriber, 10));
  }
  ~Peer() {
    if (participant == nullptr) return;
    participant->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
  }
  dds::Topic* topic(const std::string& ros, dds::TopicDataType* t) {
    dds::TypeSupport type(t);
    type.register_type(participant);
    return participant->create_topic(idl::ros_topic_to_dds(ros).name, type.get_type_name(),
                                     dds::TOPIC_QOS_DEFAULT);
  }
};

class BudgetTest : public ::testing::Test {
 protected:
  void SetUp() override {
    ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(component::default_qos_profiles_file()),
              "");
    dir_ = (fs::temp_directory_path() / ("anomnovic_budget_" + std::to_string(getpid()))).string();
    ASSERT_TRUE(anomnovic::testing::write_random_mae(anomnovic::testing::tiny_mae_config(),
                                                     dir_ + "/model", 5));
  }
  void TearDown() override { fs::remove_all(dir_); }

  component::NodeConfig config(double budget_ms) const {
    component::NodeConfig n;
    n.domain_id = kDomain;
    n.participant_profile = std::string(qos::kParticipantLoopback);
    n.image_topic = topic_name("image");
    n.detections_topic = topic_name("detections");
    n.anomaly_topic = topic_name("anomaly_detections");
    n.diagnostics_topic = topic_name("diagnostics");
    n.pipeline.model_dir = dir_ + "/model";
    n.pipeline.max_frame_width = 160;
    n.pipeline.max_frame_height = 120;
    anomnovic::testing::loose_localize(n.pipeline.localize);
    n.diagnostics_period_s = 0.2;
    n.latency_budget_ms = budget_ms;
    n.latency_window = 5;
    return n;
  }

  struct Seen {
    HealthState health = HealthState::kStale;
    int level = -1;
    std::string message, over_budget, budget, window_p99;
  };

  // Streams frames at ~25 Hz for up to 4 s until health() is `want` and a diagnostics message
  // with frames processed carries the same state; returns what was last seen.
  Seen stream_until(DetectorNode& node, HealthState want) {
    Peer peer;
    Seen seen;
    EXPECT_NE(peer.camera, nullptr);
    if (peer.camera == nullptr) return seen;
    EXPECT_TRUE(anomnovic::testing::wait_until(
        [&] {
          dds::PublicationMatchedStatus s;
          peer.camera->get_publication_matched_status(s);
          return s.current_count > 0;
        },
        10s));
    sensor_msgs::msg::Image img;
    img.header().frame_id("camera");
    img.width(160);
    img.height(120);
    img.encoding("rgb8");
    img.step(160 * 3);
    img.data(anomnovic::testing::blob_frame_rgb(160, 120, 2));
    diagnostic_msgs::msg::DiagnosticArray diag;
    dds::SampleInfo info;
    bool diag_matches = false;
    const auto end = std::chrono::steady_clock::now() + 4s;
    while (std::chrono::steady_clock::now() < end) {
      peer.camera->write(&img);
      std::this_thread::sleep_for(40ms);
      while (peer.diagnostics->take_next_sample(&diag, &info) == ReturnCode_t::RETCODE_OK) {
        if (!info.valid_data || diag.status().empty()) continue;
        const auto& st = diag.status()[0];
        bool processed = false;
        for (const auto& kv : st.values()) {
          if (kv.key() == "frames_processed" && kv.value() != "0") processed = true;
          if (kv.key() == "over_budget") seen.over_budget = kv.value();
          if (kv.key() == "latency_budget_ms") seen.budget = kv.value();
          if (kv.key() == "latency_window_p99_ms") seen.window_p99 = kv.value();
        }
        seen.level = st.level();
        seen.message = st.message();
        diag_matches = processed && seen.message.rfind(component::to_string(want), 0) == 0;
      }
      seen.health = node.health();
      if (diag_matches && seen.health == want) break;
    }
    return seen;
  }

  std::string dir_;
};

TEST_F(BudgetTest, TinyBudgetIsDegradedOnHealthAndDiagnostics) {
  auto node = DetectorNode::configure(config(0.001));  // 1 us: no frame makes it
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  const Seen s = stream_until(**node, HealthState::kDegraded);
  EXPECT_EQ(s.health, HealthState::kDegraded);
  EXPECT_EQ(s.level, 1);
  EXPECT_EQ(s.message.rfind("DEGRADED: latency p99 ", 0), 0u) << s.message;
  EXPECT_NE(s.message.find("> budget 0.001 ms over the last 5 frames"), std::string::npos)
      << s.message;
  EXPECT_EQ(s.over_budget, "true");
  EXPECT_EQ(s.budget, "0.001");
  EXPECT_GT(std::stod(s.window_p99.empty() ? "0" : s.window_p99), 0.001);
  EXPECT_GT((*node)->counters().frames_processed, 0u);
  EXPECT_EQ((*node)->counters().frames_dropped, 0u);  // DEGRADED by latency, not by loss
}

TEST_F(BudgetTest, HugeBudgetStaysOk) {
  auto node = DetectorNode::configure(config(1e6));
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  const Seen s = stream_until(**node, HealthState::kOk);
  EXPECT_EQ(s.health, HealthState::kOk);
  EXPECT_EQ(s.level, 0);
  EXPECT_EQ(s.message, "OK");
  EXPECT_EQ(s.over_budget, "false");
  EXPECT_EQ(s.budget, "1e+06");
  EXPECT_GT(std::stod(s.window_p99.empty() ? "0" : s.window_p99), 0.0);
}

TEST_F(BudgetTest, YamlKeysAndRangeErrors) {
  const std::string model = "model: {mae: " + dir_ + "/model}\n";
  auto c = component::parse_node_config(
      model + "health: {latency_budget_ms: 33.5, latency_window: 250}\n", "node.yaml");
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_EQ(c->latency_budget_ms, 33.5);
  EXPECT_EQ(c->latency_window, 250);
  auto d = component::parse_node_config(model, "node.yaml");
  ASSERT_TRUE(d);
  EXPECT_EQ(d->latency_budget_ms, 0.0);  // off by default
  EXPECT_EQ(d->latency_window, 100);
  auto neg = component::parse_node_config(model + "health: {latency_budget_ms: -1}\n", "n.yaml");
  ASSERT_FALSE(neg);
  EXPECT_NE(neg.error().message.find("n.yaml: health.latency_budget_ms: expected a number in"),
            std::string::npos)
      << neg.error().message;
  auto win = component::parse_node_config(model + "health: {latency_window: 0}\n", "n.yaml");
  ASSERT_FALSE(win);
  EXPECT_NE(win.error().message.find("health.latency_window: expected an integer in [1, 100000]"),
            std::string::npos)
      << win.error().message;
  component::NodeConfig bad = config(-5.0);
  auto e = DetectorNode::configure(bad);
  ASSERT_FALSE(e);
  EXPECT_NE(e.error().message.find("health.latency_budget_ms"), std::string::npos);
}

}  // namespace
