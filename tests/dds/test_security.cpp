// DDS Security through the component's config (node_config.hpp `security:`), on real Fast DDS
// over UDP loopback (intraprocess delivery off): tools/make_dds_security.sh makes a CA and three
// identities in a temporary folder; a DetectorNode configured from a YAML file whose security
// paths are relative to it takes frames from a secured camera writer (same CA) and a secured
// reader gets Detection2DArray with the boxes of Pipeline::process, while an unsecured reader on
// the same domain and topic matches nothing and receives nothing. Domain 226 (inside the range
// test_dds_loopback/test_dds_component draw theirs from, [50, 228); no id >= 50 is free): the
// topic names carry the process id and only participants of this run's CA authenticate, so
// other tests on the domain cannot exchange samples with this one. Every wait is bounded.
#include <gtest/gtest.h>
#include <stdlib.h>
#include <unistd.h>

#include <array>
#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/component/node_config.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "anomnovic/component/ros_qos.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "dds_test_support.hpp"
#include "random_mae.hpp"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "test_frames.hpp"
#include "vision_msgs/msg/Detection2DArrayPubSubTypes.h"

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;
using namespace anomnovic;
using anomnovic::testing::wait_until;

constexpr int kDomain = 226;

struct TempDir {  // keys and certificates go away even when an assertion fails
  std::string path;
  TempDir() {
    char tmpl[] = "/tmp/anomnovic_dds_secnode_XXXXXX";
    if (mkdtemp(tmpl) != nullptr) path = tmpl;
  }
  ~TempDir() {
    if (!path.empty()) fs::remove_all(path);
  }
};

void write_file(const std::string& path, const std::string& text) {
  std::ofstream(path, std::ios::binary) << text;
}

// One participant (secured with a profile of security_profiles.xml, or the plain loopback one)
// with a camera writer and/or a detections reader.
struct Side {
  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Subscriber* subscriber = nullptr;
  dds::Topic* image_topic = nullptr;
  dds::Topic* det_topic = nullptr;

  Side(const std::string& profile, const std::string& image, const std::string& det) {
    participant = dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
        kDomain, profile);
    if (participant == nullptr) return;
    publisher = participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
    subscriber = participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
    dds::TypeSupport it(new sensor_msgs::msg::ImagePubSubType());
    dds::TypeSupport dt(new vision_msgs::msg::Detection2DArrayPubSubType());
    it.register_type(participant);
    dt.register_type(participant);
    image_topic = participant->create_topic(idl::ros_topic_to_dds(image).name, it.get_type_name(),
                                            dds::TOPIC_QOS_DEFAULT);
    det_topic = participant->create_topic(idl::ros_topic_to_dds(det).name, dt.get_type_name(),
                                          dds::TOPIC_QOS_DEFAULT);
  }
  ~Side() {
    if (participant == nullptr) return;
    participant->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
  }
  dds::DataWriter* camera() {
    return publisher->create_datawriter(image_topic,
                                        component::ros_sensor_data_writer_qos(*publisher));
  }
  dds::DataReader* detections() {
    return subscriber->create_datareader(det_topic,
                                         component::ros_default_reader_qos(*subscriber, 100));
  }
};

sensor_msgs::msg::Image make_image(int w, int h, std::int32_t sec, const std::string& frame_id) {
  sensor_msgs::msg::Image m;
  m.header().stamp().sec(sec);
  m.header().stamp().nanosec(987654321u);
  m.header().frame_id(frame_id);
  m.width(static_cast<std::uint32_t>(w));
  m.height(static_cast<std::uint32_t>(h));
  m.encoding("rgb8");
  m.step(static_cast<std::uint32_t>(w) * 3);
  std::vector<std::uint8_t> px = anomnovic::testing::blob_frame_rgb(w, h, 7);
  m.data(std::move(px));
  return m;
}

bool have_openssl() { return std::system("command -v openssl >/dev/null 2>&1") == 0; }

// Makes CA + identities "anomnovic camera peer" in dir and loads security_profiles.xml.
void make_security(const std::string& dir) {
  const std::string cmd =
      std::string(ANOMNOVIC_SECURITY_SCRIPT) + " " + dir + " anomnovic camera peer > /dev/null";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
}

const char* kSecurityYaml =
    "security:\n"
    "  identity_ca: sec/ca.cert.pem\n"
    "  certificate: sec/anomnovic.cert.pem\n"
    "  private_key: sec/anomnovic.key.pem\n"
    "  governance: sec/governance.p7s\n"
    "  permissions: sec/permissions.p7s\n";

TEST(DdsSecurityNode, SameCaPeerGetsDetectionsAndUnsecuredPeerGetsNone) {
  if (!have_openssl()) GTEST_SKIP() << "openssl not found: cannot make certificates";
  ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(component::default_qos_profiles_file()), "");
  TempDir tmp;
  ASSERT_FALSE(tmp.path.empty());
  ASSERT_NO_FATAL_FAILURE(make_security(tmp.path + "/sec"));
  const std::string cam_profile = std::string(qos::kParticipantSecurePrefix) + "camera";
  const std::string peer_profile = std::string(qos::kParticipantSecurePrefix) + "peer";
  const std::array<qos::ProfileRef, 2> required = {
      {{cam_profile, qos::ProfileKind::kParticipantProfile},
       {peer_profile, qos::ProfileKind::kParticipantProfile}}};
  ASSERT_EQ(qos::load_profiles(tmp.path + "/sec/security_profiles.xml", required), "");

  runtime::MaeConfig m = anomnovic::testing::tiny_mae_config();
  ASSERT_TRUE(anomnovic::testing::write_random_mae(m, tmp.path + "/model", 3));

  // The node's config file: every path relative to its folder.
  const std::string pid = std::to_string(getpid());
  const std::string image_topic = "/sec_" + pid + "/image_raw";
  const std::string det_topic = "/sec_" + pid + "/detections";
  write_file(tmp.path + "/node.yaml",
             "domain_id: " + std::to_string(kDomain) +
                 "\n"
                 "topics: {image: " +
                 image_topic + ", detections: " + det_topic + ", anomaly_detections: /sec_" + pid +
                 "/anomaly, diagnostics: /sec_" + pid +
                 "/diagnostics}\n"
                 "qos: {participant: " +
                 std::string(qos::kParticipantLoopback) +
                 "}\n"
                 "model: {mae: model}\n"
                 "pipeline: {max_detections: 8, max_frame_width: 640, max_frame_height: 480}\n"
                 "localize: {table_threshold: 0.3, anomaly_threshold: 0.3, recon_threshold: "
                 "0.3, min_area: 4}\n" +
                 kSecurityYaml);
  auto cfg = component::load_node_config(tmp.path + "/node.yaml");
  ASSERT_TRUE(cfg) << cfg.error().message;
  EXPECT_EQ(cfg->security.certificate,
            (fs::path(tmp.path) / "sec/anomnovic.cert.pem").lexically_normal().string());
  EXPECT_EQ(cfg->security.permissions_ca, "");  // defaults to identity_ca

  auto node = component::DetectorNode::configure(*cfg);
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());

  Side camera(cam_profile, image_topic, det_topic);
  Side secured(peer_profile, image_topic, det_topic);
  Side plain(std::string(qos::kParticipantLoopback), image_topic, det_topic);
  ASSERT_NE(camera.participant, nullptr) << "secured camera participant (see the Fast DDS log)";
  ASSERT_NE(secured.participant, nullptr);
  ASSERT_NE(plain.participant, nullptr);
  dds::DataWriter* cam = camera.camera();
  dds::DataReader* sec_reader = secured.detections();
  dds::DataReader* plain_reader = plain.detections();
  ASSERT_NE(cam, nullptr);
  ASSERT_NE(sec_reader, nullptr);
  ASSERT_NE(plain_reader, nullptr);
  // Control: the unsecured reader works; it matches an unsecured writer of its own.
  dds::DataWriter* plain_writer = plain.publisher->create_datawriter_with_profile(
      plain.det_topic, std::string(qos::kDetectionsWriter));
  ASSERT_NE(plain_writer, nullptr);

  auto matched = [&] {
    dds::PublicationMatchedStatus ps;
    dds::SubscriptionMatchedStatus ss, us;
    cam->get_publication_matched_status(ps);
    sec_reader->get_subscription_matched_status(ss);
    plain_reader->get_subscription_matched_status(us);
    return ps.current_count > 0 && ss.current_count > 0 && us.current_count > 0;
  };
  const bool all_matched = wait_until(matched, 20s);
  dds::PublicationMatchedStatus cps;
  dds::SubscriptionMatchedStatus sss, pss;
  cam->get_publication_matched_status(cps);
  sec_reader->get_subscription_matched_status(sss);
  plain_reader->get_subscription_matched_status(pss);
  ASSERT_TRUE(all_matched) << "no match within 20 s: camera " << cps.current_count
                           << ", secured reader " << sss.current_count << ", unsecured control "
                           << pss.current_count;

  sensor_msgs::msg::Image img = make_image(320, 240, 1700000777, "secure_cam");
  auto ref = component::Pipeline::configure(cfg->pipeline);
  ASSERT_TRUE(ref) << ref.error().message;
  component::Detections want = ref->make_detections();
  ASSERT_EQ(ref->process({320, 240, component::PixelFormat::kRgb8, 960, img.data().data()}, want),
            component::ProcessStatus::kOk);
  ASSERT_GT(want.count, 0) << "no boxes on the random model: the comparison would be void";

  vision_msgs::msg::Detection2DArray got;
  dds::SampleInfo info;
  bool received = false;
  for (int i = 0; i < 50 && !received; ++i) {  // best effort camera: resend until one arrives
    ASSERT_TRUE(cam->write(&img));
    if (!sec_reader->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 200000000))) {
      continue;
    }
    while (sec_reader->take_next_sample(&got, &info) == ReturnCode_t::RETCODE_OK) {
      if (info.valid_data) received = true;
    }
  }
  ASSERT_TRUE(received) << "the same-CA reader got no Detection2DArray within 50 frames";
  EXPECT_EQ(got.header().stamp().sec(), 1700000777);
  EXPECT_EQ(got.header().stamp().nanosec(), 987654321u);
  EXPECT_EQ(got.header().frame_id(), "secure_cam");
  ASSERT_EQ(got.detections().size(), static_cast<std::size_t>(want.count));
  for (int i = 0; i < want.count; ++i) {
    const auto& d = got.detections()[static_cast<std::size_t>(i)];
    const component::Box& b = want.boxes[static_cast<std::size_t>(i)];
    EXPECT_EQ(d.bbox().center().position().x(), static_cast<double>(b.x) + 0.5 * b.w) << i;
    EXPECT_EQ(d.bbox().size_x(), static_cast<double>(b.w)) << i;
    EXPECT_EQ(d.bbox().size_y(), static_cast<double>(b.h)) << i;
    ASSERT_EQ(d.results().size(), 1u);
    EXPECT_EQ(d.results()[0].hypothesis().score(), static_cast<double>(b.score)) << i;
  }

  // 2 s more of frames (20 at 10 Hz): the node keeps publishing, the unsecured reader gets
  // only its control sample and matches only its own writer.
  vision_msgs::msg::Detection2DArray control;
  control.header().frame_id("plain_control");
  ASSERT_TRUE(plain_writer->write(&control));
  for (int i = 0; i < 20; ++i) {
    ASSERT_TRUE(cam->write(&img));
    std::this_thread::sleep_for(100ms);
  }
  int secured_more = 0;
  while (sec_reader->take_next_sample(&got, &info) == ReturnCode_t::RETCODE_OK) {
    if (info.valid_data) ++secured_more;
  }
  EXPECT_GT(secured_more, 0) << "the node stopped publishing to the secured reader";
  int plain_samples = 0, control_samples = 0;
  while (plain_reader->take_next_sample(&got, &info) == ReturnCode_t::RETCODE_OK) {
    if (!info.valid_data) continue;
    ++plain_samples;
    if (got.header().frame_id() == "plain_control") ++control_samples;
  }
  EXPECT_EQ(control_samples, 1) << "the control sample did not reach the unsecured reader";
  EXPECT_EQ(plain_samples, 1) << "the unsecured reader received the node's detections";
  dds::SubscriptionMatchedStatus us;
  plain_reader->get_subscription_matched_status(us);
  EXPECT_EQ(us.total_count, 1) << "the unsecured reader matched a secured writer";
  EXPECT_GT((*node)->counters().frames_processed, 0u);
  (*node)->deactivate();
}

// Config errors name the field and the file.
TEST(DdsSecurityNode, ConfigErrorsNameTheFieldAndFile) {
  if (!have_openssl()) GTEST_SKIP() << "openssl not found: cannot make certificates";
  TempDir tmp;
  ASSERT_FALSE(tmp.path.empty());
  ASSERT_NO_FATAL_FAILURE(make_security(tmp.path + "/sec"));
  runtime::MaeConfig m;
  m.image_size = 32;
  m.patch_size = 16;
  m.enc_width = 16;
  m.enc_depth = 1;
  m.enc_heads = 2;
  m.dec_width = 16;
  m.dec_depth = 1;
  m.dec_heads = 2;
  ASSERT_TRUE(anomnovic::testing::write_random_mae(m, tmp.path + "/model", 3));
  const std::string origin = tmp.path + "/node.yaml";
  const std::string base = std::string("model: {mae: model}\n") + kSecurityYaml;
  auto ok = component::parse_node_config(base, origin);
  ASSERT_TRUE(ok) << ok.error().message;
  EXPECT_TRUE(ok->security.enabled());

  struct Case {
    std::string yaml, want1, want2;
  };
  const std::vector<Case> cases = {
      // a missing file: field and resolved path
      {std::string("model: {mae: model}\n") +
           "security: {identity_ca: sec/ca.cert.pem, certificate: sec/nobody.cert.pem, "
           "private_key: sec/anomnovic.key.pem, governance: sec/governance.p7s, "
           "permissions: sec/permissions.p7s}\n",
       "security.certificate", (fs::path(tmp.path) / "sec/nobody.cert.pem").string()},
      // a missing field
      {std::string("model: {mae: model}\n") +
           "security: {identity_ca: sec/ca.cert.pem, certificate: sec/anomnovic.cert.pem, "
           "private_key: sec/anomnovic.key.pem, permissions: sec/permissions.p7s}\n",
       "security.governance", "missing"},
      // a folder instead of a file
      {std::string("model: {mae: model}\n") +
           "security: {identity_ca: sec, certificate: sec/anomnovic.cert.pem, "
           "private_key: sec/anomnovic.key.pem, governance: sec/governance.p7s, "
           "permissions: sec/permissions.p7s}\n",
       "security.identity_ca", "not a regular file"},
      {base + "  governanse: sec/governance.p7s\n", "security.governanse", "unknown key"},
      {"model: {mae: model}\nsecurity: {}\n", "security", "empty map"},
      {"model: {mae: model}\nsecurity: sec\n", "security", "expected a map"},
  };
  for (const Case& c : cases) {
    auto r = component::parse_node_config(c.yaml, origin);
    ASSERT_FALSE(r) << c.yaml;
    const std::string& e = r.error().message;
    EXPECT_NE(e.find(origin), std::string::npos) << e;
    EXPECT_NE(e.find(c.want1), std::string::npos) << e;
    EXPECT_NE(e.find(c.want2), std::string::npos) << e;
  }

  // A config built in code is checked by configure() too.
  component::NodeConfig n = *ok;
  n.security.private_key = tmp.path + "/sec/none.key.pem";
  auto node = component::DetectorNode::configure(n);
  ASSERT_FALSE(node);
  EXPECT_NE(node.error().message.find("security.private_key"), std::string::npos)
      << node.error().message;
  EXPECT_NE(node.error().message.find("none.key.pem"), std::string::npos);
}

}  // namespace
