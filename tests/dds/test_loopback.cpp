// Real Fast DDS loopback: ROS 2-named topics and types, our XML QoS profiles, two participants
// on 127.0.0.1 (UDPv4 only, intraprocess delivery off so samples cross the transport).
// Domain id in [50, 200) from the PID, to keep parallel runs apart. Every wait is bounded.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <filesystem>
#include <fstream>
#include <memory>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "anomnovic_msgs/msg/AnomalyDetectionsPubSubTypes.h"
#include "dds_test_support.hpp"
#include "diagnostic_msgs/msg/DiagnosticArrayPubSubTypes.h"
#include "local/BoundedImagePubSubTypes.h"
#include "sensor_msgs/msg/CompressedImagePubSubTypes.h"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "vision_msgs/msg/Detection2DArrayPubSubTypes.h"

namespace {

namespace dds = eprosima::fastdds::dds;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;

constexpr auto kMatchTimeout = 10s;
constexpr auto kReceiveTimeout = 10s;

int domain_id() { return 50 + static_cast<int>(getpid() % 150); }

std::string profiles_path() { return ANOMNOVIC_QOS_PROFILES_FILE; }

// Loads our profiles once and turns intraprocess delivery off (else two participants in one
// process would bypass UDP entirely).
void load_once() { ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(profiles_path()), ""); }

// Participant + publisher + subscriber, torn down in the destructor.
struct Node {
  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Subscriber* subscriber = nullptr;

  Node() {
    auto* f = dds::DomainParticipantFactory::get_instance();
    participant = f->create_participant_with_profile(
        domain_id(), std::string(anomnovic::qos::kParticipantLoopback));
    if (participant == nullptr) return;
    publisher = participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
    subscriber = participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
  }
  ~Node() {
    if (participant == nullptr) return;
    participant->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
  }
  Node(const Node&) = delete;
  Node& operator=(const Node&) = delete;

  dds::Topic* topic(const std::string& ros_topic, dds::TypeSupport type) {
    const auto name = anomnovic::idl::ros_topic_to_dds(ros_topic);
    if (!name.ok()) return nullptr;
    if (type.register_type(participant) != ReturnCode_t::RETCODE_OK) return nullptr;
    return participant->create_topic(name.name, type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  }
};

using anomnovic::testing::wait_until;

bool wait_matched(dds::DataWriter* w, dds::DataReader* r) {
  return wait_until(
      [&] {
        dds::PublicationMatchedStatus ps;
        dds::SubscriptionMatchedStatus ss;
        w->get_publication_matched_status(ps);
        r->get_subscription_matched_status(ss);
        return ps.current_count > 0 && ss.current_count > 0;
      },
      kMatchTimeout);
}

TEST(DdsTypes, RegisteredNamesAreRos2Names) {
  using anomnovic::idl::ros_type_to_dds;
  EXPECT_EQ(sensor_msgs::msg::ImagePubSubType().getName(),
            ros_type_to_dds("sensor_msgs/msg/Image").name);
  EXPECT_EQ(sensor_msgs::msg::dds_::Image_PubSubType().getName(),
            ros_type_to_dds("sensor_msgs/msg/Image").name);
  EXPECT_EQ(sensor_msgs::msg::CompressedImagePubSubType().getName(),
            ros_type_to_dds("sensor_msgs/msg/CompressedImage").name);
  EXPECT_EQ(vision_msgs::msg::Detection2DArrayPubSubType().getName(),
            ros_type_to_dds("vision_msgs/msg/Detection2DArray").name);
  EXPECT_EQ(diagnostic_msgs::msg::DiagnosticArrayPubSubType().getName(),
            ros_type_to_dds("diagnostic_msgs/msg/DiagnosticArray").name);
  EXPECT_EQ(anomnovic_msgs::msg::AnomalyDetectionsPubSubType().getName(),
            ros_type_to_dds("anomnovic_msgs/msg/AnomalyDetections").name);
  // ROS topics are unkeyed (dds.md §1.3): keyed and unkeyed endpoints never match.
  EXPECT_FALSE(sensor_msgs::msg::ImagePubSubType().m_isGetKeyDefined);
  EXPECT_FALSE(vision_msgs::msg::Detection2DArrayPubSubType().m_isGetKeyDefined);
  // The bounded reader type is bounded (a PREALLOCATED reader can size its pool from it).
  EXPECT_TRUE(sensor_msgs::msg::dds_::Image_PubSubType().is_bounded());
  EXPECT_GE(sensor_msgs::msg::dds_::Image_PubSubType().m_typeSize, anomnovic::idl::kMaxImageBytes);
}

TEST(DdsQos, ProfilesHoldTheDocumentedQos) {
  load_once();
  Node node;
  ASSERT_NE(node.participant, nullptr);
  dds::DataReaderQos rq;
  ASSERT_EQ(node.subscriber->get_datareader_qos_from_profile(
                std::string(anomnovic::qos::kCameraReader), rq),
            ReturnCode_t::RETCODE_OK);
  EXPECT_EQ(rq.reliability().kind, dds::BEST_EFFORT_RELIABILITY_QOS);
  EXPECT_EQ(rq.durability().kind, dds::VOLATILE_DURABILITY_QOS);
  EXPECT_EQ(rq.history().kind, dds::KEEP_LAST_HISTORY_QOS);
  EXPECT_EQ(rq.history().depth, 1);
  dds::DataWriterQos wq;
  ASSERT_EQ(node.publisher->get_datawriter_qos_from_profile(
                std::string(anomnovic::qos::kDetectionsWriter), wq),
            ReturnCode_t::RETCODE_OK);
  EXPECT_EQ(wq.reliability().kind, dds::RELIABLE_RELIABILITY_QOS);
  EXPECT_EQ(wq.durability().kind, dds::VOLATILE_DURABILITY_QOS);
  EXPECT_EQ(wq.history().kind, dds::KEEP_LAST_HISTORY_QOS);
  EXPECT_EQ(wq.history().depth, 10);
}

TEST(DdsQos, LoadProfilesReportsMissingFileAndProfile) {
  const std::string missing = "/nonexistent-dir/profiles.xml";
  const std::string e1 = anomnovic::qos::load_profiles(missing);
  EXPECT_NE(e1.find(missing), std::string::npos) << e1;
  EXPECT_NE(e1.find("cannot open"), std::string::npos) << e1;

  // A profile that exists in no loaded file, and one asked for with the wrong kind.
  const std::array<anomnovic::qos::ProfileRef, 1> absent = {
      {{"anomnovic_no_such_profile", anomnovic::qos::ProfileKind::kDataReaderProfile}}};
  const std::string e2 = anomnovic::qos::load_profiles(profiles_path(), absent);
  EXPECT_NE(e2.find("anomnovic_no_such_profile"), std::string::npos) << e2;
  EXPECT_NE(e2.find("data_reader"), std::string::npos) << e2;
  const std::array<anomnovic::qos::ProfileRef, 1> wrong_kind = {
      {{anomnovic::qos::kCameraReader, anomnovic::qos::ProfileKind::kDataWriterProfile}}};
  const std::string e3 = anomnovic::qos::load_profiles(profiles_path(), wrong_kind);
  EXPECT_NE(e3.find(std::string(anomnovic::qos::kCameraReader)), std::string::npos) << e3;
}

// The default participant profile (SHM + UDPv4, 4 MiB) is accepted by Fast DDS.
TEST(DdsQos, DefaultParticipantProfileCreatesAParticipant) {
  load_once();
  auto* f = dds::DomainParticipantFactory::get_instance();
  dds::DomainParticipant* p =
      f->create_participant_with_profile(domain_id(), std::string(anomnovic::qos::kParticipant));
  ASSERT_NE(p, nullptr);
  EXPECT_EQ(f->delete_participant(p), ReturnCode_t::RETCODE_OK);
}

// Our own message survives CDR serialize -> deserialize through its generated type support.
TEST(DdsTypes, AnomalyDetectionsRoundTrip) {
  anomnovic_msgs::msg::AnomalyDetections in;
  in.header().stamp().sec(12);
  in.header().stamp().nanosec(34u);
  in.header().frame_id("cam");
  in.image_width(1280);
  in.image_height(720);
  for (int k = 0; k < 3; ++k) {
    anomnovic_msgs::msg::AnomalyDetection d;
    d.bbox().center().position().x(10.0 * k);
    d.bbox().center().position().y(5.0 + k);
    d.bbox().size_x(20.0);
    d.bbox().size_y(30.0 + k);
    d.noun(k == 0 ? "banana" : (k == 1 ? "screwdriver" : ""));
    d.novic_log_prob(-0.5f * k);
    d.anomaly_score(0.9f - 0.1f * k);
    d.score(0.25f * k);
    in.detections().push_back(d);
  }
  in.preprocess_ms(1.5f);
  in.mae_ms(20.25f);
  in.localize_ms(2.0f);
  in.crops_ms(0.75f);
  in.classify_ms(30.5f);
  in.total_ms(55.0f);

  anomnovic_msgs::msg::AnomalyDetectionsPubSubType type;
  eprosima::fastrtps::rtps::SerializedPayload_t payload(type.getSerializedSizeProvider(&in)());
  ASSERT_TRUE(type.serialize(&in, &payload));
  EXPECT_EQ(payload.encapsulation, CDR_LE);  // XCDR1 little endian, what ROS 2 rmws send
  anomnovic_msgs::msg::AnomalyDetections out;
  ASSERT_TRUE(type.deserialize(&payload, &out));
  EXPECT_TRUE(out == in);
  EXPECT_EQ(out.detections()[1].noun(), "screwdriver");
  EXPECT_EQ(out.classify_ms(), 30.5f);
}

sensor_msgs::msg::Image make_image(std::uint32_t rows, std::uint32_t cols, std::int32_t sec,
                                   std::uint32_t seed) {
  sensor_msgs::msg::Image img;
  img.header().stamp().sec(sec);
  img.header().stamp().nanosec(567890123u);
  img.header().frame_id("camera_color_optical_frame");
  img.height(rows);
  img.width(cols);
  img.encoding("rgb8");
  img.is_bigendian(0);
  img.step(cols * 3);
  std::vector<std::uint8_t> data(static_cast<std::size_t>(rows) * cols * 3);
  std::mt19937 rng(seed);
  for (auto& b : data) b = static_cast<std::uint8_t>(rng());
  img.data(std::move(data));
  return img;
}

// A sensor-data camera publisher (ROS SensorDataQoS: BE, VOLATILE, KEEP_LAST 5, as
// rmw_fastrtps sets it up) -> our camera-reader profile on the bounded Image_ type.
TEST(DdsLoopback, SensorDataImageReachesCameraReader) {
  load_once();
  Node cam, us;
  ASSERT_NE(cam.participant, nullptr);
  ASSERT_NE(us.participant, nullptr);
  dds::Topic* wt =
      cam.topic("/camera/image_raw", dds::TypeSupport(new sensor_msgs::msg::ImagePubSubType()));
  dds::Topic* rt = us.topic("/camera/image_raw",
                            dds::TypeSupport(new sensor_msgs::msg::dds_::Image_PubSubType()));
  ASSERT_NE(wt, nullptr);
  ASSERT_NE(rt, nullptr);
  EXPECT_EQ(wt->get_name(), "rt/camera/image_raw");
  EXPECT_EQ(rt->get_type_name(), "sensor_msgs::msg::dds_::Image_");

  dds::DataWriterQos wq = cam.publisher->get_default_datawriter_qos();
  wq.reliability().kind = dds::BEST_EFFORT_RELIABILITY_QOS;
  wq.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  wq.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  wq.history().depth = 5;
  wq.endpoint().history_memory_policy =
      eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE;
  wq.data_sharing().off();
  dds::DataWriter* w = cam.publisher->create_datawriter(wt, wq);
  dds::DataReader* r =
      us.subscriber->create_datareader_with_profile(rt, std::string(anomnovic::qos::kCameraReader));
  ASSERT_NE(w, nullptr);
  ASSERT_NE(r, nullptr);
  ASSERT_TRUE(wait_matched(w, r)) << "no match within the timeout on domain " << domain_id();

  // Oversized frame (above the 8 MiB cap): the reader must drop it. Sent first, then normal
  // frames; best effort may lose early samples (dds.md P6), so send until one arrives.
  sensor_msgs::msg::Image big = make_image(1700, 1800, 99, 7);  // 9.18 MB > kMaxImageBytes
  ASSERT_GT(big.data().size(), anomnovic::idl::kMaxImageBytes);
  sensor_msgs::msg::Image img = make_image(480, 640, 1234, 42);
  auto out = std::make_unique<sensor_msgs::msg::dds_::Image_>();
  dds::SampleInfo info;
  bool got = false;
  int big_seen = 0;
  for (int i = 0; i < 100 && !got; ++i) {
    if (i < 3) {
      ASSERT_TRUE(w->write(&big));
    }
    ASSERT_EQ(w->write(&img), true);
    const auto end = std::chrono::steady_clock::now() + 100ms;
    while (std::chrono::steady_clock::now() < end && !got) {
      if (!r->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 20000000))) continue;
      while (r->take_next_sample(out.get(), &info) == ReturnCode_t::RETCODE_OK) {
        if (!info.valid_data) continue;
        if (out->header().stamp().sec() == 99) ++big_seen;
        if (out->header().stamp().sec() == 1234) got = true;
        if (got) break;
      }
    }
  }
  ASSERT_TRUE(got) << "no image received in 100 tries";
  EXPECT_EQ(big_seen, 0) << "a frame above the cap got through";
  EXPECT_EQ(out->header().stamp().sec(), 1234);
  EXPECT_EQ(out->header().stamp().nanosec(), 567890123u);
  EXPECT_EQ(out->header().frame_id(), "camera_color_optical_frame");
  EXPECT_EQ(out->height(), 480u);
  EXPECT_EQ(out->width(), 640u);
  EXPECT_EQ(out->encoding(), "rgb8");
  EXPECT_EQ(out->is_bigendian(), 0);
  EXPECT_EQ(out->step(), 640u * 3u);
  ASSERT_EQ(out->data().size(), img.data().size());
  EXPECT_TRUE(out->data() == img.data()) << "pixel bytes differ";
}

// A RELIABLE camera publisher (ROS default QoS) must match the best-effort camera reader too.
TEST(DdsLoopback, ReliableCameraPublisherMatchesCameraReader) {
  load_once();
  Node cam, us;
  ASSERT_NE(cam.participant, nullptr);
  ASSERT_NE(us.participant, nullptr);
  dds::Topic* wt =
      cam.topic("/camera/image_raw", dds::TypeSupport(new sensor_msgs::msg::ImagePubSubType()));
  dds::Topic* rt = us.topic("/camera/image_raw",
                            dds::TypeSupport(new sensor_msgs::msg::dds_::Image_PubSubType()));
  ASSERT_NE(wt, nullptr);
  ASSERT_NE(rt, nullptr);
  dds::DataWriterQos wq = cam.publisher->get_default_datawriter_qos();
  wq.reliability().kind = dds::RELIABLE_RELIABILITY_QOS;
  wq.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  wq.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  wq.history().depth = 10;
  wq.endpoint().history_memory_policy =
      eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE;
  dds::DataWriter* w = cam.publisher->create_datawriter(wt, wq);
  dds::DataReader* r =
      us.subscriber->create_datareader_with_profile(rt, std::string(anomnovic::qos::kCameraReader));
  ASSERT_NE(w, nullptr);
  ASSERT_NE(r, nullptr);
  EXPECT_TRUE(wait_matched(w, r));
}

// Our detections-writer profile -> a reader with ROS default QoS (RELIABLE, VOLATILE, KL 10).
TEST(DdsLoopback, DetectionsReachRosDefaultReader) {
  load_once();
  Node us, ros;
  ASSERT_NE(us.participant, nullptr);
  ASSERT_NE(ros.participant, nullptr);
  dds::Topic* wt = us.topic("/anomnovic/detections",
                            dds::TypeSupport(new vision_msgs::msg::Detection2DArrayPubSubType()));
  dds::Topic* rt = ros.topic("/anomnovic/detections",
                             dds::TypeSupport(new vision_msgs::msg::Detection2DArrayPubSubType()));
  ASSERT_NE(wt, nullptr);
  ASSERT_NE(rt, nullptr);
  EXPECT_EQ(wt->get_name(), "rt/anomnovic/detections");
  EXPECT_EQ(wt->get_type_name(), "vision_msgs::msg::dds_::Detection2DArray_");
  dds::DataWriter* w = us.publisher->create_datawriter_with_profile(
      wt, std::string(anomnovic::qos::kDetectionsWriter));
  dds::DataReaderQos rq = ros.subscriber->get_default_datareader_qos();
  rq.reliability().kind = dds::RELIABLE_RELIABILITY_QOS;
  rq.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  rq.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  rq.history().depth = 10;
  dds::DataReader* r = ros.subscriber->create_datareader(rt, rq);
  ASSERT_NE(w, nullptr);
  ASSERT_NE(r, nullptr);
  ASSERT_TRUE(wait_matched(w, r)) << "no match within the timeout on domain " << domain_id();

  vision_msgs::msg::Detection2DArray msg;
  msg.header().stamp().sec(77);
  msg.header().stamp().nanosec(5u);
  msg.header().frame_id("camera_color_optical_frame");
  for (int k = 0; k < 2; ++k) {
    vision_msgs::msg::Detection2D d;
    d.header(msg.header());
    d.bbox().center().position().x(100.5 + k);
    d.bbox().center().position().y(200.25);
    d.bbox().center().theta(0.0);
    d.bbox().size_x(30.0);
    d.bbox().size_y(40.0 + k);
    vision_msgs::msg::ObjectHypothesisWithPose h;
    h.hypothesis().class_id(k == 0 ? "coffee mug" : "stapler");
    h.hypothesis().score(0.75 - 0.25 * k);
    h.pose().pose().orientation().w(1.0);
    for (int i = 0; i < 36; ++i) h.pose().covariance()[i] = 0.5 * i + k;  // all distinct
    d.results().push_back(h);
    d.id("");
    msg.detections().push_back(d);
  }
  // Reliable and both sides matched: one write must arrive.
  ASSERT_TRUE(w->write(&msg));
  ASSERT_TRUE(r->wait_for_unread_message(eprosima::fastrtps::Duration_t(
      static_cast<std::int32_t>(
          std::chrono::duration_cast<std::chrono::seconds>(kReceiveTimeout).count()),
      0)));
  vision_msgs::msg::Detection2DArray got;
  dds::SampleInfo info;
  ASSERT_EQ(r->take_next_sample(&got, &info), ReturnCode_t::RETCODE_OK);
  ASSERT_TRUE(info.valid_data);
  EXPECT_EQ(got.header().stamp().sec(), 77);
  EXPECT_EQ(got.header().stamp().nanosec(), 5u);
  EXPECT_EQ(got.header().frame_id(), "camera_color_optical_frame");
  ASSERT_EQ(got.detections().size(), 2u);
  for (int k = 0; k < 2; ++k) {
    const auto& d = got.detections()[k];
    EXPECT_EQ(d.bbox().center().position().x(), 100.5 + k);  // exact: doubles copied bitwise
    EXPECT_EQ(d.bbox().center().position().y(), 200.25);
    EXPECT_EQ(d.bbox().size_y(), 40.0 + k);
    ASSERT_EQ(d.results().size(), 1u);
    EXPECT_EQ(d.results()[0].hypothesis().class_id(), k == 0 ? "coffee mug" : "stapler");
    EXPECT_EQ(d.results()[0].hypothesis().score(), 0.75 - 0.25 * k);
    EXPECT_EQ(d.results()[0].pose().pose().orientation().w(), 1.0);
    for (int i = 0; i < 36; ++i) {
      EXPECT_EQ(d.results()[0].pose().covariance()[i], 0.5 * i + k) << "covariance " << i;
    }
  }
}

// DDS Security (PKI-DH, Access-Permissions, AES-GCM-GMAC) with tools/make_dds_security.sh:
// two identities of one CA exchange detections; an unsecured participant never matches.
TEST(DdsSecurity, SecuredPeersExchangeAndUnsecuredIsShutOut) {
  if (std::system("command -v openssl >/dev/null 2>&1") != 0) {
    GTEST_SKIP() << "openssl not found: cannot make certificates";
  }
  load_once();
  char tmpl[] = "/tmp/anomnovic_dds_sec_XXXXXX";
  ASSERT_NE(mkdtemp(tmpl), nullptr);
  const std::string dir = tmpl;
  struct RemoveDir {  // keys and certificates go away even when an assertion fails
    std::string path;
    ~RemoveDir() { std::filesystem::remove_all(path); }
  } remove_dir{dir};
  const std::string cmd =
      std::string(ANOMNOVIC_SECURITY_SCRIPT) + " " + dir + " anomnovic peer > /dev/null";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  const std::string secure_us = std::string(anomnovic::qos::kParticipantSecurePrefix) + "anomnovic";
  const std::string secure_peer = std::string(anomnovic::qos::kParticipantSecurePrefix) + "peer";
  const std::array<anomnovic::qos::ProfileRef, 2> required = {
      {{secure_us, anomnovic::qos::ProfileKind::kParticipantProfile},
       {secure_peer, anomnovic::qos::ProfileKind::kParticipantProfile}}};
  ASSERT_EQ(anomnovic::qos::load_profiles(dir + "/security_profiles.xml", required), "");

  auto* f = dds::DomainParticipantFactory::get_instance();
  dds::DomainParticipant* pw = f->create_participant_with_profile(domain_id(), secure_us);
  dds::DomainParticipant* pr = f->create_participant_with_profile(domain_id(), secure_peer);
  ASSERT_NE(pw, nullptr) << "secure participant creation failed (see Fast DDS log)";
  ASSERT_NE(pr, nullptr);
  Node plain;  // unsecured loopback participant
  ASSERT_NE(plain.participant, nullptr);

  auto make_topic = [](dds::DomainParticipant* p) {
    dds::TypeSupport t(new vision_msgs::msg::Detection2DArrayPubSubType());
    EXPECT_EQ(t.register_type(p), ReturnCode_t::RETCODE_OK);
    return p->create_topic("rt/anomnovic/detections", t.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  };
  dds::Topic* tw = make_topic(pw);
  dds::Topic* tr = make_topic(pr);
  dds::Topic* tp =
      plain.topic("/anomnovic/detections",
                  dds::TypeSupport(new vision_msgs::msg::Detection2DArrayPubSubType()));
  ASSERT_NE(tw, nullptr);
  ASSERT_NE(tr, nullptr);
  ASSERT_NE(tp, nullptr);
  dds::Publisher* pub = pw->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
  dds::Subscriber* sub = pr->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
  dds::DataWriter* w =
      pub->create_datawriter_with_profile(tw, std::string(anomnovic::qos::kDetectionsWriter));
  dds::DataReaderQos rq = sub->get_default_datareader_qos();
  rq.reliability().kind = dds::RELIABLE_RELIABILITY_QOS;
  rq.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  rq.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  rq.history().depth = 10;
  dds::DataReader* r = sub->create_datareader(tr, rq);
  dds::DataReaderQos prq = plain.subscriber->get_default_datareader_qos();
  prq.reliability().kind = dds::BEST_EFFORT_RELIABILITY_QOS;  // requests the least
  dds::DataReader* rp = plain.subscriber->create_datareader(tp, prq);
  ASSERT_NE(w, nullptr);
  ASSERT_NE(r, nullptr);
  ASSERT_NE(rp, nullptr);
  ASSERT_TRUE(wait_matched(w, r)) << "secured peers did not match";

  vision_msgs::msg::Detection2DArray msg;
  msg.header().stamp().sec(5);
  msg.header().frame_id("secure");
  ASSERT_TRUE(w->write(&msg));
  ASSERT_TRUE(r->wait_for_unread_message(eprosima::fastrtps::Duration_t(10, 0)));
  vision_msgs::msg::Detection2DArray got;
  dds::SampleInfo info;
  ASSERT_EQ(r->take_next_sample(&got, &info), ReturnCode_t::RETCODE_OK);
  EXPECT_EQ(got.header().frame_id(), "secure");

  // The unsecured reader has had the whole handshake time to match; give it 2 s more. Counted on
  // the secured writer's side: the unsecured reader's own count would also include any unsecured
  // writer of another test that happens to share this domain (ctest -j2; the domain is pid-based).
  std::this_thread::sleep_for(2s);
  dds::PublicationMatchedStatus ws;
  w->get_publication_matched_status(ws);
  EXPECT_EQ(ws.total_count, 1) << "the secured writer matched more than the secured reader: an "
                                  "unsecured reader matched it";

  pw->delete_contained_entities();
  pr->delete_contained_entities();
  f->delete_participant(pw);
  f->delete_participant(pr);
}

}  // namespace
