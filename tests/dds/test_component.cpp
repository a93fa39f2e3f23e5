// The DDS component (dds_node.hpp) on real Fast DDS over UDP loopback (intraprocess delivery
// off, so samples cross the transport): images from a ROS sensor-data writer -> detections;
// bad frames counted by reason; keep-latest under overload; no heap allocation on the
// processing thread; YAML config errors. Domain ids >= 60, distinct per test; every wait is
// bounded.
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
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
#include <mutex>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "alloc_counter.hpp"
#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/component/node_config.hpp"
#include "anomnovic/component/pipeline.hpp"
#include "anomnovic/component/ros_qos.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "anomnovic_msgs/msg/AnomalyDetectionsPubSubTypes.h"
#include "dds_test_support.hpp"
#include "diagnostic_msgs/msg/DiagnosticArrayPubSubTypes.h"
#include "random_mae.hpp"
#include "run_command.hpp"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "test_frames.hpp"
#include "tiny_classifier.hpp"
#include "vision_msgs/msg/Detection2DArrayPubSubTypes.h"

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;
using namespace anomnovic;
using component::DetectorNode;
using component::FrameReject;

// Six ids per process, in [60, 228).
int domain_id(int test) { return 60 + static_cast<int>(getpid() % 28) * 6 + test; }

void load_once() {
  ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(component::default_qos_profiles_file()), "");
}

using anomnovic::testing::wait_until;

// The test's side: a camera writer (ROS sensor-data QoS) and ROS-default readers.
struct Peer {
  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Subscriber* subscriber = nullptr;
  dds::DataWriter* camera = nullptr;
  dds::DataReader* detections = nullptr;
  dds::DataReader* anomalies = nullptr;
  dds::DataReader* diagnostics = nullptr;

  explicit Peer(int domain) {
    participant = dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
        domain, std::string(qos::kParticipantLoopback));
    if (participant == nullptr) return;
    publisher = participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
    subscriber = participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
    dds::Topic* it = topic("/camera/image_raw", new sensor_msgs::msg::ImagePubSubType());
    dds::Topic* dt =
        topic("/anomnovic/detections", new vision_msgs::msg::Detection2DArrayPubSubType());
    dds::Topic* at = topic("/anomnovic/anomaly_detections",
                           new anomnovic_msgs::msg::AnomalyDetectionsPubSubType());
    dds::Topic* gt = topic("/diagnostics", new diagnostic_msgs::msg::DiagnosticArrayPubSubType());
    camera = publisher->create_datawriter(it, component::ros_sensor_data_writer_qos(*publisher));
    detections = reader(dt, 100);
    anomalies = reader(at, 100);
    diagnostics = reader(gt, 10);
  }
  ~Peer() {
    if (participant == nullptr) return;
    participant->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
  }
  dds::Topic* topic(const std::string& ros, eprosima::fastdds::dds::TopicDataType* t) {
    dds::TypeSupport type(t);
    type.register_type(participant);
    return participant->create_topic(idl::ros_topic_to_dds(ros).name, type.get_type_name(),
                                     dds::TOPIC_QOS_DEFAULT);
  }
  dds::DataReader* reader(dds::Topic* t, int depth) {
    return subscriber->create_datareader(t, component::ros_default_reader_qos(*subscriber, depth));
  }
  bool matched() const {
    dds::PublicationMatchedStatus ps;
    dds::SubscriptionMatchedStatus ss, sa;
    camera->get_publication_matched_status(ps);
    detections->get_subscription_matched_status(ss);
    anomalies->get_subscription_matched_status(sa);
    return ps.current_count > 0 && ss.current_count > 0 && sa.current_count > 0;
  }
};

sensor_msgs::msg::Image make_image(int w, int h, unsigned seed, std::int32_t sec,
                                   const std::string& frame_id) {
  sensor_msgs::msg::Image m;
  m.header().stamp().sec(sec);
  m.header().stamp().nanosec(123456789u);
  m.header().frame_id(frame_id);
  m.width(static_cast<std::uint32_t>(w));
  m.height(static_cast<std::uint32_t>(h));
  m.encoding("rgb8");
  m.step(static_cast<std::uint32_t>(w) * 3);
  std::vector<std::uint8_t> px = anomnovic::testing::blob_frame_rgb(w, h, seed);
  m.data(std::move(px));
  return m;
}

void stamp_now(sensor_msgs::msg::Image& m) {
  const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                      std::chrono::system_clock::now().time_since_epoch())
                      .count();
  m.header().stamp().sec(static_cast<std::int32_t>(ns / 1000000000));
  m.header().stamp().nanosec(static_cast<std::uint32_t>(ns % 1000000000));
}

double wall_s() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

class ComponentTest : public ::testing::Test {
 protected:
  void SetUp() override {
    load_once();
    dir_ = (fs::temp_directory_path() /
            ("anomnovic_component_" + std::to_string(getpid()) + "_" +
             ::testing::UnitTest::GetInstance()->current_test_info()->name()))
               .string();
  }
  void TearDown() override { fs::remove_all(dir_); }

  // A tiny random MAE (64 px) with thresholds loose enough to give boxes.
  component::NodeConfig config(int domain, int image_size = 64, int width = 32, int depth = 1) {
    runtime::MaeConfig c;
    c.image_size = image_size;
    c.patch_size = 16;
    c.enc_width = width;
    c.enc_depth = depth;
    c.enc_heads = 2;
    c.dec_width = 32;
    c.dec_depth = 1;
    c.dec_heads = 2;
    EXPECT_TRUE(anomnovic::testing::write_random_mae(c, dir_ + "/model", 3));
    component::NodeConfig n;
    n.domain_id = domain;
    n.participant_profile = std::string(qos::kParticipantLoopback);
    n.pipeline.model_dir = dir_ + "/model";
    n.pipeline.max_detections = 8;
    n.pipeline.max_frame_width = 640;
    n.pipeline.max_frame_height = 480;
    anomnovic::testing::loose_localize(n.pipeline.localize);
    n.diagnostics_period_s = 0.2;
    n.stale_after_s = 0.6;
    return n;
  }
  std::string dir_;
};

TEST_F(ComponentTest, SensorDataImageGivesTheDetectionsOfPipelineProcess) {
  const component::NodeConfig cfg = config(domain_id(0));
  auto node = DetectorNode::configure(cfg);
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  Peer peer(cfg.domain_id);
  ASSERT_NE(peer.camera, nullptr);
  ASSERT_TRUE(wait_until([&] { return peer.matched(); }, 10s)) << "no match";
  std::this_thread::sleep_for(300ms);  // > one diagnostics period, no frame yet
  EXPECT_EQ((*node)->health(), component::HealthState::kStale);

  sensor_msgs::msg::Image img = make_image(320, 240, 1, 1700000123, "camera_color_optical_frame");
  // The reference: Pipeline::process on the same pixels, separately configured.
  auto ref = component::Pipeline::configure(cfg.pipeline);
  ASSERT_TRUE(ref) << ref.error().message;
  component::Detections want = ref->make_detections();
  ASSERT_EQ(ref->process({320, 240, component::PixelFormat::kRgb8, 960, img.data().data()}, want),
            component::ProcessStatus::kOk);
  ASSERT_GT(want.count, 0) << "no boxes on the random model: the comparison would be void";

  vision_msgs::msg::Detection2DArray got;
  dds::SampleInfo info;
  bool received = false;
  for (int i = 0; i < 50 && !received; ++i) {  // best effort: resend until one arrives
    ASSERT_TRUE(peer.camera->write(&img));
    if (!peer.detections->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 200000000))) {
      continue;
    }
    while (peer.detections->take_next_sample(&got, &info) == ReturnCode_t::RETCODE_OK) {
      if (info.valid_data) received = true;
    }
  }
  ASSERT_TRUE(received) << "no Detection2DArray within 50 tries";
  EXPECT_EQ(got.header().stamp().sec(), 1700000123);
  EXPECT_EQ(got.header().stamp().nanosec(), 123456789u);
  EXPECT_EQ(got.header().frame_id(), "camera_color_optical_frame");
  ASSERT_EQ(got.detections().size(), static_cast<std::size_t>(want.count));
  for (int i = 0; i < want.count; ++i) {
    const auto& d = got.detections()[static_cast<std::size_t>(i)];
    const component::Box& b = want.boxes[static_cast<std::size_t>(i)];
    EXPECT_EQ(d.header().frame_id(), "camera_color_optical_frame");
    EXPECT_EQ(d.header().stamp().sec(), 1700000123);
    EXPECT_EQ(d.bbox().center().position().x(), static_cast<double>(b.x) + 0.5 * b.w) << i;
    EXPECT_EQ(d.bbox().center().position().y(), static_cast<double>(b.y) + 0.5 * b.h) << i;
    EXPECT_EQ(d.bbox().size_x(), static_cast<double>(b.w)) << i;
    EXPECT_EQ(d.bbox().size_y(), static_cast<double>(b.h)) << i;
    ASSERT_EQ(d.results().size(), 1u);
    EXPECT_EQ(d.results()[0].hypothesis().class_id(), "object");
    EXPECT_EQ(d.results()[0].hypothesis().score(), static_cast<double>(b.score));
    EXPECT_EQ(d.results()[0].pose().pose().orientation().w(), 1.0);
  }
  // The anomaly message of the same frame, with stage times.
  anomnovic_msgs::msg::AnomalyDetections an;
  ASSERT_TRUE(wait_until(
      [&] {
        while (peer.anomalies->take_next_sample(&an, &info) == ReturnCode_t::RETCODE_OK) {
          if (info.valid_data) return true;
        }
        return false;
      },
      5s));
  EXPECT_EQ(an.header().frame_id(), "camera_color_optical_frame");
  EXPECT_EQ(an.image_width(), 320u);
  EXPECT_EQ(an.image_height(), 240u);
  EXPECT_EQ(an.detections().size(), static_cast<std::size_t>(want.count));
  EXPECT_GT(an.mae_ms(), 0.0f);
  EXPECT_GE(an.total_ms(), an.mae_ms());
  // Diagnostics (every 0.2 s here): counters and state.
  diagnostic_msgs::msg::DiagnosticArray diag;
  bool have_diag = false;
  ASSERT_TRUE(wait_until(
      [&] {
        while (peer.diagnostics->take_next_sample(&diag, &info) == ReturnCode_t::RETCODE_OK) {
          if (!info.valid_data || diag.status().empty()) continue;
          for (const auto& kv : diag.status()[0].values()) {
            if (kv.key() == "frames_processed" && kv.value() != "0") have_diag = true;
          }
        }
        return have_diag;
      },
      5s));
  EXPECT_EQ(diag.status()[0].name(), "anomnovic: detector");
  EXPECT_EQ((*node)->health(), component::HealthState::kOk);
  // No frame for longer than stale_after_s (0.6 s): STALE, also on the topic (level 3).
  EXPECT_TRUE(wait_until([&] { return (*node)->health() == component::HealthState::kStale; }, 3s));
  EXPECT_TRUE(wait_until(
      [&] {
        while (peer.diagnostics->take_next_sample(&diag, &info) == ReturnCode_t::RETCODE_OK) {
          if (info.valid_data && !diag.status().empty() && diag.status()[0].level() == 3 &&
              diag.status()[0].message() == "STALE") {
            return true;
          }
        }
        return false;
      },
      3s));

  // Lifecycle: deactivate stops the flow, activate restarts it without re-configuring.
  (*node)->deactivate();
  EXPECT_FALSE((*node)->active());
  const auto processed = (*node)->counters().frames_processed;
  ASSERT_TRUE((*node)->activate());
  ASSERT_TRUE(wait_until([&] { return peer.matched(); }, 10s));
  EXPECT_TRUE(wait_until(
      [&] {
        peer.camera->write(&img);
        std::this_thread::sleep_for(20ms);
        return (*node)->counters().frames_processed > processed;
      },
      10s));
}

TEST_F(ComponentTest, ConfigureNamesTheBadFieldOrProfile) {
  component::NodeConfig cfg = config(domain_id(0));
  cfg.pipeline.cpus = {100000};  // no such CPU
  auto e1 = DetectorNode::configure(cfg);
  ASSERT_FALSE(e1);
  EXPECT_NE(e1.error().message.find("pipeline.cpus"), std::string::npos) << e1.error().message;
  cfg = config(domain_id(0));
  cfg.camera_reader_profile = "no_such_reader_profile";
  auto e2 = DetectorNode::configure(cfg);
  ASSERT_FALSE(e2);
  EXPECT_NE(e2.error().message.find("no_such_reader_profile"), std::string::npos)
      << e2.error().message;
  cfg = config(domain_id(0));
  cfg.detections_topic = "/bad//topic";
  auto e3 = DetectorNode::configure(cfg);
  ASSERT_FALSE(e3);
  EXPECT_NE(e3.error().message.find("topics.detections"), std::string::npos) << e3.error().message;
  cfg = config(domain_id(0));
  cfg.pipeline.cpus = {0};  // one thread pinned to CPU 0: fine
  EXPECT_TRUE(DetectorNode::configure(cfg));
}

TEST_F(ComponentTest, BadFramesAreCountedByReasonAndTheNextValidFrameIsProcessed) {
  component::NodeConfig cfg = config(domain_id(1));
  cfg.pipeline.max_frame_height = 1024;  // lets the 32-bit-wrap frame reach the size check
  auto node = DetectorNode::configure(cfg);
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  Peer peer(cfg.domain_id);
  ASSERT_TRUE(wait_until([&] { return peer.matched(); }, 10s));

  auto frame = [](std::uint32_t w, std::uint32_t h, const char* enc, std::uint32_t step,
                  std::size_t bytes) {
    sensor_msgs::msg::Image m;
    m.header().frame_id("bad");
    m.width(w);
    m.height(h);
    m.encoding(enc);
    m.step(step);
    m.data(std::vector<std::uint8_t>(bytes, 7));
    return m;
  };
  struct Case {
    const char* what;
    sensor_msgs::msg::Image msg;
    FrameReject reason;
  };
  std::vector<Case> cases;
  cases.push_back({"unknown encoding", frame(8, 4, "yuv422", 24, 96), FrameReject::kEncoding});
  cases.push_back({"zero width", frame(0, 4, "rgb8", 0, 96), FrameReject::kZeroSize});
  cases.push_back({"zero height", frame(8, 0, "mono8", 8, 0), FrameReject::kZeroSize});
  cases.push_back({"huge width", frame(5000, 1, "rgb8", 15000, 15000), FrameReject::kTooLarge});
  cases.push_back({"empty data", frame(8, 4, "rgb8", 24, 0), FrameReject::kEmptyData});
  cases.push_back({"step < width*3", frame(8, 4, "rgb8", 23, 92), FrameReject::kStepTooSmall});
  cases.push_back({"step*height != size", frame(8, 4, "bgr8", 24, 95), FrameReject::kSizeMismatch});
  // 4194305 * 1024 = 2^32 + 1024: a 32-bit product equals the 1024 data bytes.
  cases.push_back(
      {"32-bit wrap", frame(16, 1024, "rgb8", 4194305u, 1024), FrameReject::kSizeMismatch});
  sensor_msgs::msg::Image good = make_image(160, 120, 2, 5, "good");

  for (auto& c : cases) {
    SCOPED_TRACE(c.what);
    const component::NodeCounters before = (*node)->counters();
    const auto idx = static_cast<std::size_t>(c.reason);
    ASSERT_TRUE(wait_until(
        [&] {
          peer.camera->write(&c.msg);
          std::this_thread::sleep_for(10ms);
          return (*node)->counters().rejected[idx] > before.rejected[idx];
        },
        5s))
        << "not rejected as " << component::to_string(c.reason);
    const component::NodeCounters after = (*node)->counters();
    for (std::size_t r = 0; r < after.rejected.size(); ++r) {
      if (r != idx) {
        EXPECT_EQ(after.rejected[r], before.rejected[r]) << "reason " << r;
      }
    }
    EXPECT_EQ(after.frames_processed, before.frames_processed) << "a bad frame was processed";
    // The next valid frame goes through.
    ASSERT_TRUE(wait_until(
        [&] {
          peer.camera->write(&good);
          std::this_thread::sleep_for(10ms);
          return (*node)->counters().frames_processed > after.frames_processed;
        },
        5s));
  }
}

// Records, on the processing thread, the stamp of each frame and that thread's heap calls.
struct Recorder {
  std::mutex mu;  // the test reads under it; the observer only stores into preallocated arrays
  static constexpr int kMax = 4096;
  std::vector<std::uint64_t> allocs = std::vector<std::uint64_t>(kMax);
  std::vector<std::int64_t> stamps = std::vector<std::int64_t>(kMax);
  std::vector<float> total_ms = std::vector<float>(kMax);
  std::atomic<int> n{0};
  static void observe(void* ctx, const component::Detections& d, std::int32_t sec,
                      std::uint32_t nsec) noexcept {
    auto* r = static_cast<Recorder*>(ctx);
    const int k = r->n.load(std::memory_order_relaxed);
    if (k >= kMax) return;
    r->allocs[static_cast<std::size_t>(k)] = anomnovic::testing::thread_heap_allocations();
    r->stamps[static_cast<std::size_t>(k)] = static_cast<std::int64_t>(sec) * 1000000000 + nsec;
    r->total_ms[static_cast<std::size_t>(k)] = d.times.total_ms;
    r->n.store(k + 1, std::memory_order_release);
  }
};

TEST_F(ComponentTest, ProcessingThreadAllocatesNothingOver300Frames) {
  const component::NodeConfig cfg = config(domain_id(2));
  Recorder rec;
  auto node = DetectorNode::configure(cfg, {&Recorder::observe, &rec});
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  Peer peer(cfg.domain_id);
  ASSERT_TRUE(wait_until([&] { return peer.matched(); }, 10s));
  sensor_msgs::msg::Image img = make_image(320, 240, 3, 0, "camera");
  const int kWarmup = 20, kFrames = 300;
  const auto end = std::chrono::steady_clock::now() + 60s;
  while (rec.n.load() < kWarmup + kFrames + 1 && std::chrono::steady_clock::now() < end) {
    stamp_now(img);
    peer.camera->write(&img);
    std::this_thread::sleep_for(4ms);
  }
  const int n = rec.n.load(std::memory_order_acquire);
  ASSERT_GE(n, kWarmup + kFrames + 1) << "too few frames processed in 60 s";
  const std::uint64_t a0 = rec.allocs[kWarmup];
  const std::uint64_t a1 = rec.allocs[kWarmup + kFrames];
  EXPECT_EQ(a1 - a0, 0u) << "heap calls on the processing thread over " << kFrames
                         << " frames (slot handoff, preprocess, MAE, localize, result ring)";
  // The per-thread counter does count (here, on the test's thread).
  const std::uint64_t t0 = anomnovic::testing::thread_heap_allocations();
  auto* probe = new std::vector<int>(100);
  EXPECT_GE(anomnovic::testing::thread_heap_allocations() - t0, 2u);
  delete probe;
}

TEST_F(ComponentTest, OverloadKeepsTheNewestFrameAndBoundsTheAge) {
  // A slower model (224 px, width 256, 4 blocks) so 3x the processing rate is reachable.
  component::NodeConfig cfg = config(domain_id(3), 224, 256, 4);
  Recorder rec;
  auto node = DetectorNode::configure(cfg, {&Recorder::observe, &rec});
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  Peer peer(cfg.domain_id);
  ASSERT_TRUE(wait_until([&] { return peer.matched(); }, 10s));
  sensor_msgs::msg::Image img = make_image(320, 240, 4, 0, "camera");
  // Processing time: the mean of 10 frames sent one at a time.
  for (int k = 0; k < 10; ++k) {
    const int before = rec.n.load();
    ASSERT_TRUE(wait_until(
        [&] {
          stamp_now(img);
          peer.camera->write(&img);
          return wait_until([&] { return rec.n.load() > before; }, 300ms);
        },
        10s));
  }
  double t_ms = 0;
  for (int k = 0; k < 10; ++k) t_ms += rec.total_ms[static_cast<std::size_t>(rec.n.load() - 1 - k)];
  t_ms /= 10;
  const double period_ms = std::max(0.5, t_ms / 3.5);
  std::printf("processing %.2f ms/frame; sending every %.2f ms for 2 s\n", t_ms, period_ms);
  vision_msgs::msg::Detection2DArray d;
  dds::SampleInfo info;
  while (peer.detections->take_next_sample(&d, &info) == ReturnCode_t::RETCODE_OK) {
  }
  const component::NodeCounters c0 = (*node)->counters();
  const int n0 = rec.n.load();
  std::vector<double> ages;
  std::int64_t last_sent = 0;
  int sent = 0;
  auto drain = [&] {
    while (peer.detections->take_next_sample(&d, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      ages.push_back(wall_s() - (d.header().stamp().sec() + d.header().stamp().nanosec() * 1e-9));
    }
  };
  bool saw_degraded = false;  // > half of the frames of a diagnostics period dropped
  const auto start = std::chrono::steady_clock::now();
  auto next = start;
  while (std::chrono::steady_clock::now() - start < 2s) {
    stamp_now(img);
    last_sent = static_cast<std::int64_t>(img.header().stamp().sec()) * 1000000000 +
                img.header().stamp().nanosec();
    peer.camera->write(&img);
    ++sent;
    next += std::chrono::microseconds(static_cast<int>(period_ms * 1000));
    std::this_thread::sleep_until(next);
    drain();
    if ((*node)->health() == component::HealthState::kDegraded) saw_degraded = true;
  }
  // Let the last frame finish.
  wait_until(
      [&] {
        drain();
        const auto c = (*node)->counters();
        return c.frames_processed + c.frames_dropped + c.rejected_total() >= c.frames_in;
      },
      5s);
  std::this_thread::sleep_for(200ms);
  drain();
  const component::NodeCounters c1 = (*node)->counters();
  const std::uint64_t in = c1.frames_in - c0.frames_in;
  const std::uint64_t processed = c1.frames_processed - c0.frames_processed;
  const std::uint64_t dropped = c1.frames_dropped - c0.frames_dropped;
  std::printf("sent %d, in %llu, processed %llu, dropped %llu\n", sent,
              static_cast<unsigned long long>(in), static_cast<unsigned long long>(processed),
              static_cast<unsigned long long>(dropped));
  EXPECT_GE(static_cast<double>(in), 2.0 * static_cast<double>(processed))
      << "the load was not >= 3x the processing rate";
  EXPECT_GT(dropped, 0u);
  EXPECT_TRUE(saw_degraded) << "health never DEGRADED while most frames were dropped";
  EXPECT_EQ(in, processed + dropped) << "every frame taken is processed or counted as dropped";
  // The newest frame is processed: the last one processed is the last one sent, up to the
  // frames the transport itself lost (best effort).
  const int n1 = rec.n.load();
  ASSERT_GT(n1, n0);
  const std::int64_t last_processed = rec.stamps[static_cast<std::size_t>(n1 - 1)];
  const std::uint64_t lost_in_transport = static_cast<std::uint64_t>(sent) - in;
  if (lost_in_transport == 0) {
    EXPECT_EQ(last_processed, last_sent) << "the newest frame was not the last processed";
  } else {
    EXPECT_GT(last_processed,
              last_sent - static_cast<std::int64_t>((lost_in_transport + 1) * period_ms * 1.5e6));
  }
  // Age of each processed frame at the subscriber: at most one frame waiting plus one in
  // processing (and transport). A FIFO would reach ~(1 - 1/3.5) * 2 s = 1.4 s here. p90 is held
  // to that bound; the worst case gets slack for a descheduled thread on a shared machine.
  ASSERT_FALSE(ages.empty());
  std::sort(ages.begin(), ages.end());
  const double worst = ages.back();
  const double p90 = ages[ages.size() * 9 / 10];
  const double bound_s = (4.0 * t_ms + 150.0) * 1e-3;
  std::printf("age of processed frames: p90 %.1f ms, worst %.1f ms (bounds %.1f / 600 ms), %zu\n",
              p90 * 1e3, worst * 1e3, bound_s * 1e3, ages.size());
  EXPECT_LT(p90, bound_s);
  EXPECT_LT(worst, 0.6);
}

TEST(NodeConfigYaml, GoodFileParsesAndPathsAreRelativeToIt) {
  const std::string yaml = R"(
domain_id: 42
topics: {image: /cam/front/image_raw, detections: /perception/dets}
model: {mae: models/m}
pipeline: {max_detections: 5, threads: 2, cpus: [0, 1], placement: static,
           max_frame_width: 800, max_frame_height: 600}
localize: {table_threshold: 0.4, connectivity: 4, recon_channel_weight: [0.2, 0.3, 0.4],
           mae_shifts: 2, mae_zoom: 1.41, split_depth: 4, split_rise: 1,
           score_mix: 0.5}
health: {stale_after_s: 3}
)";
  auto c = component::parse_node_config(yaml, "/etc/anomnovic/node.yaml");
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_EQ(c->domain_id, 42);
  EXPECT_EQ(c->image_topic, "/cam/front/image_raw");
  EXPECT_EQ(c->anomaly_topic, "/anomnovic/anomaly_detections");  // default kept
  EXPECT_EQ(c->pipeline.model_dir, "/etc/anomnovic/models/m");
  EXPECT_EQ(c->pipeline.max_detections, 5);
  EXPECT_EQ(c->pipeline.cpus, (std::vector<int>{0, 1}));
  EXPECT_EQ(c->pipeline.placement, runtime::Placement::kStatic);
  EXPECT_EQ(c->pipeline.max_frame_width, 800);
  EXPECT_FLOAT_EQ(c->pipeline.localize.table_threshold, 0.4f);
  EXPECT_EQ(c->pipeline.localize.connectivity, 4);
  EXPECT_FLOAT_EQ(c->pipeline.localize.recon_channel_weight[2], 0.4f);
  EXPECT_EQ(c->pipeline.localize.mae_shifts, 2);
  EXPECT_FLOAT_EQ(c->pipeline.localize.mae_zoom, 1.41f);
  EXPECT_EQ(c->pipeline.localize.split_depth, 4);
  EXPECT_EQ(c->pipeline.localize.split_rise, 1);
  EXPECT_FLOAT_EQ(c->pipeline.localize.score_mix, 0.5f);
  EXPECT_DOUBLE_EQ(c->stale_after_s, 3.0);
}

// The model's localize.json is the base: its learned score (rescore) is kept unless the YAML
// turns it off.
TEST(NodeConfigYaml, ModelRescoreCanBeTurnedOff) {
  const fs::path dir =
      fs::temp_directory_path() / ("anomnovic_rescore_" + std::to_string(getpid()));
  fs::create_directories(dir / "m");
  std::ofstream(dir / "m" / "localize.json")
      << R"({"min_area": 9, "rescore": {"bias": -1, "weights": {"score": 3}}})";
  const std::string origin = (dir / "node.yaml").string();
  auto on = component::parse_node_config("model: {mae: m}\n", origin);
  ASSERT_TRUE(on) << on.error().message;
  EXPECT_TRUE(on->pipeline.localize.rescore);
  EXPECT_FLOAT_EQ(on->pipeline.localize.rescore_weight[0], 3.0f);
  EXPECT_EQ(on->pipeline.localize.min_area, 9);
  auto off = component::parse_node_config("model: {mae: m}\nlocalize: {rescore: false}\n", origin);
  ASSERT_TRUE(off) << off.error().message;
  EXPECT_FALSE(off->pipeline.localize.rescore);
  auto kept = component::parse_node_config("model: {mae: m}\nlocalize: {rescore: true}\n", origin);
  ASSERT_TRUE(kept) << kept.error().message;
  EXPECT_TRUE(kept->pipeline.localize.rescore);
  fs::remove_all(dir);
}

// A model's variants (step 12) come from its localize.json; the YAML can only turn them off,
// and turning the learned score off turns them off too (they are pooled by it).
TEST(NodeConfigYaml, ModelVariantsCanBeTurnedOff) {
  const fs::path dir =
      fs::temp_directory_path() / ("anomnovic_variants_" + std::to_string(getpid()));
  fs::create_directories(dir / "m");
  std::ofstream(dir / "m" / "localize.json")
      << R"({"rescore": {"bias": -1, "weights": {"score": 3}}, "variant_iou": 0.5,)"
      << R"( "variants": [{"anomaly_threshold": 0.9}, {"split_depth": 4}]})";
  const std::string origin = (dir / "node.yaml").string();
  auto on = component::parse_node_config("model: {mae: m}\n", origin);
  ASSERT_TRUE(on) << on.error().message;
  ASSERT_EQ(on->pipeline.localize.variants.size(), 2u);
  EXPECT_FLOAT_EQ(on->pipeline.localize.variants[0].anomaly_threshold, 0.9f);
  EXPECT_TRUE(on->pipeline.localize.variants[1].rescore);  // inherited from the file's top level
  EXPECT_FLOAT_EQ(on->pipeline.localize.variant_iou, 0.5f);
  auto iou =
      component::parse_node_config("model: {mae: m}\nlocalize: {variant_iou: 0.6}\n", origin);
  ASSERT_TRUE(iou) << iou.error().message;
  EXPECT_FLOAT_EQ(iou->pipeline.localize.variant_iou, 0.6f);
  auto soft =
      component::parse_node_config("model: {mae: m}\nlocalize: {variant_soft: 2}\n", origin);
  ASSERT_TRUE(soft) << soft.error().message;
  EXPECT_FLOAT_EQ(soft->pipeline.localize.variant_soft, 2.0f);
  EXPECT_EQ(iou->pipeline.localize.variants.size(), 2u);
  auto off = component::parse_node_config("model: {mae: m}\nlocalize: {variants: false}\n", origin);
  ASSERT_TRUE(off) << off.error().message;
  EXPECT_TRUE(off->pipeline.localize.variants.empty());
  EXPECT_TRUE(off->pipeline.localize.rescore);
  auto no_score =
      component::parse_node_config("model: {mae: m}\nlocalize: {rescore: false}\n", origin);
  ASSERT_TRUE(no_score) << no_score.error().message;
  EXPECT_TRUE(no_score->pipeline.localize.variants.empty());
  // model.localize picks another file of thresholds (relative to the YAML's folder), e.g. a
  // model's localize-plain.json; a bad one is named.
  std::ofstream(dir / "m" / "plain.json") << R"({"min_area": 7})";
  auto plain = component::parse_node_config("model: {mae: m, localize: m/plain.json}\n", origin);
  ASSERT_TRUE(plain) << plain.error().message;
  EXPECT_EQ(plain->pipeline.localize.min_area, 7);
  EXPECT_TRUE(plain->pipeline.localize.variants.empty());
  auto missing = component::parse_node_config("model: {mae: m, localize: nope.json}\n", origin);
  ASSERT_FALSE(missing);
  EXPECT_NE(missing.error().message.find("model.localize: "), std::string::npos)
      << missing.error().message;
  EXPECT_NE(missing.error().message.find("nope.json: cannot open"), std::string::npos)
      << missing.error().message;
  fs::remove_all(dir);
}

TEST(NodeConfigYaml, EveryBadFieldIsNamed) {
  struct Case {
    const char* yaml;
    const char* must_contain;
  };
  const Case cases[] = {
      {"model: {mae: m}\ndomain_id: 300\n", "domain_id: expected an integer in [0, 232], got 300"},
      {"model: {mae: m}\ndomain_id: abc\n", "domain_id: expected an integer"},
      {"domain_id: 1\n", "model.mae: missing"},
      {"model: {mae: m}\ntopics: {image: \"camera//raw\"}\n", "topics.image"},
      {"model: {mae: m}\npipeline: {max_detections: 0}\n", "pipeline.max_detections"},
      {"model: {mae: m}\npipeline: {threads: 2, cpus: \"0-2\"}\n", "pipeline.cpus"},
      {"model: {mae: m}\npipeline: {cpus: \"zero\"}\n", "pipeline.cpus"},
      {"model: {mae: m}\npipeline: {placement: random}\n", "pipeline.placement"},
      {"model: {mae: m}\npipeline: {max_detection: 3}\n", "pipeline.max_detection: unknown key"},
      {"model: {mae: m}\nlocalize: {table_threshold: high}\n", "localize.table_threshold"},
      {"model: {mae: m}\nlocalize: {connectivity: 6}\n", "connectivity"},
      {"model: {mae: m}\nlocalize: {mae_shifts: 0}\n", "mae_shifts"},
      {"model: {mae: m}\nlocalize: {mae_zoom: 9}\n", "mae_zoom"},
      {"model: {mae: m}\nlocalize: {split_depth: -2}\n", "split_depth"},
      {"model: {mae: m}\nlocalize: {rescore: true}\n",
       "localize.rescore: true needs the weights of a tuned localize.json"},
      {"model: {mae: m}\nlocalize: {rescore: 1.5}\n", "localize.rescore"},
      {"model: {mae: m}\nlocalize: {variants: true}\n",
       "localize.variants: true needs the variants of a tuned localize.json"},
      {"model: {mae: m}\nlocalize: {variant_iou: 2}\n", "variant_iou"},
      {"model: {mae: m}\nlocalize: {variant_soft: -1}\n", "variant_soft"},
      {"model: {mae: m}\nlocalize: {recon_channel_weight: [1, 2]}\n",
       "localize.recon_channel_weight"},
      {"model: {mae: m}\nhealth: {stale_after_s: 0}\n", "health.stale_after_s"},
      {"model: {mae: m}\nqos: {participant: [a]}\n", "qos.participant"},
      {"model: {mae: m}\nextra: 1\n", "extra: unknown key"},
      {"model: m\n", "model: expected a map"},
      {"- a\n- b\n", "expected a YAML map"},
      {"model: {mae: m\n", "not valid YAML"},
  };
  for (const auto& c : cases) {
    auto r = component::parse_node_config(c.yaml, "cfg.yaml");
    ASSERT_FALSE(r) << c.yaml;
    EXPECT_NE(r.error().message.find(c.must_contain), std::string::npos)
        << c.yaml << " -> " << r.error().message;
    EXPECT_EQ(r.error().message.rfind("cfg.yaml", 0), 0u) << r.error().message;
  }
}

// With a classifier: each Detection2D's class_id is the noun Pipeline::process gives the box
// (boxes beyond the classifier's max_crops stay "object"); the score stays the anomaly score.
TEST_F(ComponentTest, ClassifierNounsAreTheClassIds) {
  const std::string fixtures = ANOMNOVIC_FIXTURES_DIR;
  if (!fs::exists(fixtures + "/novic-decoder/config.json")) GTEST_SKIP() << "no fixtures";
  component::NodeConfig cfg = config(domain_id(5));
  ASSERT_TRUE(anomnovic::testing::write_tiny_classifier(fixtures, dir_ + "/cls", 2));
  cfg.pipeline.classifier_dir = dir_ + "/cls";
  cfg.pipeline.classifier.max_crops = 2;
  auto node = DetectorNode::configure(cfg);
  ASSERT_TRUE(node) << node.error().message;
  ASSERT_TRUE((*node)->activate());
  Peer peer(cfg.domain_id);
  ASSERT_TRUE(wait_until([&] { return peer.matched(); }, 10s)) << "no match";
  sensor_msgs::msg::Image img = make_image(320, 240, 1, 1700000123, "cam");
  auto ref = component::Pipeline::configure(cfg.pipeline);
  ASSERT_TRUE(ref) << ref.error().message;
  component::Detections want = ref->make_detections();
  ASSERT_EQ(ref->process({320, 240, component::PixelFormat::kRgb8, 960, img.data().data()}, want),
            component::ProcessStatus::kOk);
  ASSERT_GT(want.classified, 0);
  vision_msgs::msg::Detection2DArray got;
  dds::SampleInfo info;
  bool received = false;
  for (int i = 0; i < 50 && !received; ++i) {
    ASSERT_TRUE(peer.camera->write(&img));
    if (!peer.detections->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 200000000))) {
      continue;
    }
    while (peer.detections->take_next_sample(&got, &info) == ReturnCode_t::RETCODE_OK) {
      if (info.valid_data) received = true;
    }
  }
  ASSERT_TRUE(received) << "no Detection2DArray within 50 tries";
  ASSERT_EQ(got.detections().size(), static_cast<std::size_t>(want.count));
  for (int i = 0; i < want.count; ++i) {
    const auto& h = got.detections()[static_cast<std::size_t>(i)].results().at(0).hypothesis();
    const std::string noun = i < want.classified
                                 ? want.classes[static_cast<std::size_t>(i)].best().noun
                                 : std::string("object");
    EXPECT_FALSE(noun.empty()) << i;
    EXPECT_EQ(h.class_id(), noun) << i;
    const float anomaly = want.boxes[static_cast<std::size_t>(i)].score;
    const float score = i < want.classified
                            ? component::detection_score(
                                  want.classes[static_cast<std::size_t>(i)].best().score, anomaly)
                            : anomaly;
    EXPECT_EQ(h.score(), static_cast<double>(score)) << i;
    if (i < want.classified) {
      EXPECT_LT(score, anomaly) << i;
    }
  }
  // AnomalyDetections: noun, log-prob, both scores, classifier stage times.
  anomnovic_msgs::msg::AnomalyDetections an;
  ASSERT_TRUE(wait_until(
      [&] {
        while (peer.anomalies->take_next_sample(&an, &info) == ReturnCode_t::RETCODE_OK) {
          if (info.valid_data) return true;
        }
        return false;
      },
      5s));
  ASSERT_EQ(an.detections().size(), static_cast<std::size_t>(want.count));
  for (int i = 0; i < want.classified; ++i) {
    const auto& d = an.detections()[static_cast<std::size_t>(i)];
    const auto& n = want.classes[static_cast<std::size_t>(i)].best();
    EXPECT_EQ(d.noun(), n.noun) << i;
    EXPECT_EQ(d.novic_log_prob(), n.score) << i;
    EXPECT_EQ(d.anomaly_score(), want.boxes[static_cast<std::size_t>(i)].score) << i;
    EXPECT_EQ(d.score(), component::detection_score(n.score, d.anomaly_score())) << i;
  }
  for (int i = want.classified; i < want.count; ++i) {
    EXPECT_EQ(an.detections()[static_cast<std::size_t>(i)].noun(), "") << i;
  }
  EXPECT_GT(an.crops_ms(), 0.0f);
  EXPECT_GT(an.classify_ms(), 0.0f);
}

TEST(NodeConfigYaml, ClassifierSection) {
  const fs::path dir =
      fs::temp_directory_path() / ("anomnovic_nodecfg_cls_" + std::to_string(getpid()));
  fs::create_directories(dir);
  std::ofstream(dir / "classes.txt") << "cup\n\nbowl\n";
  const std::string origin = (dir / "node.yaml").string();
  auto c = component::parse_node_config(
      "model: {mae: m}\nclassifier: {model: cls, classes: classes.txt, beam: 5, mode: r, "
      "max_crops: 4, temperature: 0.5}\n",
      origin);
  ASSERT_TRUE(c) << c.error().message;
  EXPECT_EQ(c->pipeline.classifier_dir, (dir / "cls").string());
  const component::ClassifierOptions& o = c->pipeline.classifier;
  EXPECT_EQ(o.beam, 5);
  EXPECT_EQ(o.max_crops, 4);
  EXPECT_EQ(o.mode, component::ClassifierMode::kRenorm);
  EXPECT_FLOAT_EQ(o.temperature, 0.5f);
  ASSERT_TRUE(o.classes.has_value());
  EXPECT_EQ(o.classes->names, (std::vector<std::string>{"cup", "bowl"}));
  EXPECT_EQ(o.classes->lines, (std::vector<int>{1, 3}));
  // Without the section: no classifier.
  auto plain = component::parse_node_config("model: {mae: m}\n", origin);
  ASSERT_TRUE(plain);
  EXPECT_TRUE(plain->pipeline.classifier_dir.empty());
  const std::pair<const char*, const char*> bad[] = {
      {"classifier: {classes: classes.txt}", "classifier.model: missing"},
      {"classifier: {model: cls, mode: x}", "classifier.mode: expected p, r or greedy"},
      {"classifier: {model: cls, beam: 0}", "classifier.beam"},
      {"classifier: {model: cls, classes: nothere.txt}", "classifier.classes:"},
      {"classifier: {model: cls, top: 3}", "classifier.top: unknown key"},
  };
  for (const auto& [yaml, part] : bad) {
    auto r = component::parse_node_config(std::string("model: {mae: m}\n") + yaml + "\n", origin);
    ASSERT_FALSE(r) << yaml;
    EXPECT_NE(r.error().message.find(part), std::string::npos) << r.error().message;
  }
  fs::remove_all(dir);
}

// Writes `n` PNG frames (160 x 120) named f00.png ... into dir.
void write_frames(const std::string& dir, int n) {
  fs::create_directories(dir);
  for (int k = 0; k < n; ++k) {
    sensor_msgs::msg::Image m = make_image(160, 120, 10u + static_cast<unsigned>(k), 0, "");
    const std::string path = dir + "/f" + std::to_string(100 + k).substr(1) + ".ppm";
    std::ofstream o(path, std::ios::binary);
    o << "P6\n160 120\n255\n";
    o.write(reinterpret_cast<const char*>(m.data().data()),
            static_cast<std::streamsize>(m.data().size()));
  }
}

class ComponentCliTest : public ComponentTest {};

// Three processes on one domain: `run` (stopped by SIGTERM), `play` (frame_id = file name),
// `echo` (prints and draws the detections onto the played images).
TEST_F(ComponentCliTest, RunPlayEchoAcrossProcessesAndSigtermStopsRun) {
  const component::NodeConfig cfg = config(domain_id(4));
  write_frames(dir_ + "/frames", 4);
  const std::string d = std::to_string(cfg.domain_id);
  std::ofstream(dir_ + "/node.yaml") << "domain_id: " << d
                                     << "\nqos: {participant: anomnovic_participant_loopback}\n"
                                        "model: {mae: model}\n"
                                        "pipeline: {max_frame_width: 640, max_frame_height: 480}\n"
                                        "localize: {table_threshold: 0.3, anomaly_threshold: 0.3, "
                                        "recon_threshold: 0.3, min_area: 4}\n";
  const std::string a = ANOMNOVIC_CLI_PATH;
  const std::string script =
      "cd " + dir_ + "; " + a + " run --config node.yaml --duration 60 > run.log 2>&1 & RP=$!; " +
      a + " echo --domain " + d + " --loopback --count 5 --timeout 20 --images frames --out drawn" +
      " > echo.log 2>&1 & EP=$!; sleep 1; " + a + " play --images frames --rate 20 --frames 60" +
      " --domain " + d + " --loopback --frame-id-from-file > play.log 2>&1; wait $EP; " +
      "kill -TERM $RP; wait $RP; echo run_rc=$?";
  const auto r = anomnovic::testing::run_command("timeout 90 sh -c '" + script + "'");
  auto slurp = [&](const std::string& f) {
    std::ifstream in(dir_ + "/" + f);
    return std::string(std::istreambuf_iterator<char>(in), {});
  };
  const std::string run_log = slurp("run.log"), echo_log = slurp("echo.log");
  EXPECT_NE(r.output.find("run_rc=0"), std::string::npos) << r.output << run_log;
  EXPECT_NE(run_log.find("stopped: frames in"), std::string::npos) << run_log;
  EXPECT_EQ(run_log.find("processed 0,"), std::string::npos) << run_log;
  // Five lines "<sec>.<nsec> fNN.ppm <n> [x y w h object score]...".
  int lines = 0;
  std::istringstream es(echo_log);
  for (std::string line; std::getline(es, line);) {
    if (line.find(" f0") == std::string::npos) continue;
    ++lines;
    EXPECT_NE(line.find(".ppm "), std::string::npos) << line;
  }
  EXPECT_EQ(lines, 5) << echo_log << slurp("play.log");
  int drawn = 0;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir_ + "/drawn", ec)) {
    drawn += e.path().extension() == ".png" ? 1 : 0;
  }
  EXPECT_GE(drawn, 1);
}

TEST_F(ComponentCliTest, DemoWritesAnnotatedFramesAndALatencySummary) {
  const component::NodeConfig cfg = config(domain_id(5));
  write_frames(dir_ + "/frames", 3);
  const auto r = anomnovic::testing::run_command(
      "timeout 90 " + std::string(ANOMNOVIC_CLI_PATH) + " demo --model " + cfg.pipeline.model_dir +
      " --images " + dir_ + "/frames --out " + dir_ + "/out --frames 12 --rate 20 --domain " +
      std::to_string(cfg.domain_id));
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("end to end (stamp -> echo)"), std::string::npos) << r.output;
  std::ifstream in(dir_ + "/out/latency.json");
  ASSERT_TRUE(in);
  const std::string json(std::istreambuf_iterator<char>(in), {});
  EXPECT_NE(json.find("\"frames_processed\""), std::string::npos) << json;
  EXPECT_NE(json.find("\"mae\""), std::string::npos) << json;
  for (const char* f : {"f00.png", "f01.png", "f02.png"}) {
    EXPECT_TRUE(fs::exists(dir_ + "/out/" + f)) << f << "\n" << r.output;
  }
}

TEST(NodeCli, RunAndDemoRefuseBadInputWithAClearMessage) {
  const std::string dir =
      (fs::temp_directory_path() / ("anomnovic_node_cli_" + std::to_string(getpid()))).string();
  fs::create_directories(dir);
  std::ofstream(dir + "/bad.yaml") << "model: {mae: no-such-model}\npipeline: {threads: 0}\n";
  auto r = anomnovic::testing::run_command(std::string(ANOMNOVIC_CLI_PATH) + " run --config " +
                                           dir + "/bad.yaml");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find("pipeline.threads"), std::string::npos) << r.output;
  std::ofstream(dir + "/missing.yaml") << "model: {mae: no-such-model}\n";
  r = anomnovic::testing::run_command(std::string(ANOMNOVIC_CLI_PATH) + " run --config " + dir +
                                      "/missing.yaml");
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find("no-such-model"), std::string::npos) << r.output;
  r = anomnovic::testing::run_command(std::string(ANOMNOVIC_CLI_PATH) + " demo --model " + dir +
                                      "/nope --images " + dir);
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.output.find("no MAE model there"), std::string::npos) << r.output;
  fs::remove_all(dir);
}

}  // namespace
