// Recovery of the DDS component (dds_node.hpp) without restarting it, on real Fast DDS over UDP
// loopback (intraprocess delivery off): a camera writer deleted and recreated mid-stream (in the
// same participant, and with a new participant), a camera publisher process killed with SIGKILL
// and replaced, a detections subscriber that joins late, and one that leaves and rejoins
// (reliability.md rows 8 and 10). Domains 228-231 (test_dds_loopback and test_dds_component
// draw theirs from [50, 228), test_dds_cyclone uses 232); every topic name carries the process
// id, so two runs of this test at once on one host do not exchange samples. Every wait is
// bounded.
#include <gtest/gtest.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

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
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/component/node_config.hpp"
#include "anomnovic/component/ros_qos.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "dds_test_support.hpp"
#include "random_mae.hpp"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "test_frames.hpp"
#include "vision_msgs/msg/Detection2DArrayPubSubTypes.h"

extern char** environ;

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;
using namespace anomnovic;
using anomnovic::testing::wait_until;
using component::DetectorNode;
using Clock = std::chrono::steady_clock;

constexpr int kWriterRestartDomain = 228;
constexpr int kKilledPublisherDomain = 229;
constexpr int kLateJoinerDomain = 230;
constexpr int kRejoinDomain = 231;

// "/recovery_<pid>/<name>": unique per process.
std::string topic_name(const std::string& name) {
  return "/recovery_" + std::to_string(getpid()) + "/" + name;
}

// Per-frame record of the processing thread, indexed by header.stamp.sec (< kMaxSec):
// count[sec] = boxes + 1 once processed; last_sec = the newest processed frame.
struct Processed {
  static constexpr int kMaxSec = 1 << 16;
  std::vector<std::atomic<int>> count = std::vector<std::atomic<int>>(kMaxSec);
  std::atomic<int> last_sec{-1};
  static void observe(void* ctx, const component::Detections& d, std::int32_t sec,
                      std::uint32_t) noexcept {
    auto* self = static_cast<Processed*>(ctx);
    if (sec < 0 || sec >= kMaxSec) return;
    self->count[static_cast<std::size_t>(sec)].store(d.count + 1);
    self->last_sec.store(sec);
  }
};

dds::Topic* make_topic(dds::DomainParticipant* p, const std::string& ros, dds::TopicDataType* t) {
  dds::TypeSupport type(t);
  type.register_type(p);
  return p->create_topic(idl::ros_topic_to_dds(ros).name, type.get_type_name(),
                         dds::TOPIC_QOS_DEFAULT);
}

dds::DomainParticipant* make_participant(int domain) {
  return dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
      domain, std::string(qos::kParticipantLoopback));
}

void delete_participant(dds::DomainParticipant*& p) {
  if (p == nullptr) return;
  p->delete_contained_entities();
  dds::DomainParticipantFactory::get_instance()->delete_participant(p);
  p = nullptr;
}

// A camera: its own participant and a ROS sensor-data writer; the writer can be deleted and
// recreated, the participant replaced.
struct Camera {
  int domain;
  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Topic* topic = nullptr;
  dds::DataWriter* writer = nullptr;

  explicit Camera(int d) : domain(d) { create_participant(); }
  ~Camera() { delete_participant(participant); }
  void create_participant() {
    participant = make_participant(domain);
    if (participant == nullptr) return;
    publisher = participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
    topic = make_topic(participant, topic_name("camera/image_raw"),
                       new sensor_msgs::msg::ImagePubSubType());
    create_writer();
  }
  void create_writer() {
    writer = publisher->create_datawriter(topic, component::ros_sensor_data_writer_qos(*publisher));
  }
  void delete_writer() {
    ASSERT_EQ(publisher->delete_datawriter(writer), ReturnCode_t::RETCODE_OK);
    writer = nullptr;
  }
  void replace_participant() {
    delete_participant(participant);
    writer = nullptr;
    create_participant();
  }
  bool matched() const {
    dds::PublicationMatchedStatus s;
    return writer != nullptr &&
           writer->get_publication_matched_status(s) == ReturnCode_t::RETCODE_OK &&
           s.current_count > 0;
  }
};

// A ROS-default detections subscriber in its own participant; the reader can be deleted and
// recreated, the participant replaced.
struct Subscriber {
  int domain;
  dds::DomainParticipant* participant = nullptr;
  dds::Subscriber* subscriber = nullptr;
  dds::Topic* topic = nullptr;
  dds::DataReader* reader = nullptr;

  explicit Subscriber(int d) : domain(d) { create_participant(); }
  ~Subscriber() { delete_participant(participant); }
  void create_participant() {
    participant = make_participant(domain);
    if (participant == nullptr) return;
    subscriber = participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
    topic = make_topic(participant, topic_name("anomnovic/detections"),
                       new vision_msgs::msg::Detection2DArrayPubSubType());
    create_reader();
  }
  void create_reader() {
    reader =
        subscriber->create_datareader(topic, component::ros_default_reader_qos(*subscriber, 100));
  }
  void delete_reader() {
    ASSERT_EQ(subscriber->delete_datareader(reader), ReturnCode_t::RETCODE_OK);
    reader = nullptr;
  }
  // Takes every valid sample into *out.
  void take(std::vector<vision_msgs::msg::Detection2DArray>* out) {
    vision_msgs::msg::Detection2DArray m;
    dds::SampleInfo info;
    while (reader->take_next_sample(&m, &info) == ReturnCode_t::RETCODE_OK) {
      if (info.valid_data) out->push_back(m);
    }
  }
};

sensor_msgs::msg::Image make_image(int w, int h, unsigned seed) {
  sensor_msgs::msg::Image m;
  m.width(static_cast<std::uint32_t>(w));
  m.height(static_cast<std::uint32_t>(h));
  m.encoding("rgb8");
  m.step(static_cast<std::uint32_t>(w) * 3);
  std::vector<std::uint8_t> px = anomnovic::testing::blob_frame_rgb(w, h, seed);
  m.data(std::move(px));
  return m;
}

// Writes frames from its own thread every `period`, header.stamp.sec counting up from the
// first; the writer can be swapped (or set to null: nothing is sent) while it runs.
class Streamer {
 public:
  Streamer(int first_sec, std::chrono::milliseconds period)
      : img_(make_image(160, 120, 7)), next_sec_(first_sec), period_(period) {
    thread_ = std::thread([this] { loop(); });
  }
  ~Streamer() {
    stop_.store(true);
    thread_.join();
  }
  void set_writer(dds::DataWriter* w, const std::string& frame_id) {
    std::lock_guard<std::mutex> lock(mu_);
    writer_ = w;
    img_.header().frame_id(frame_id);
  }
  int next_sec() {
    std::lock_guard<std::mutex> lock(mu_);
    return next_sec_;
  }

 private:
  void loop() {
    while (!stop_.load()) {
      {
        std::lock_guard<std::mutex> lock(mu_);
        if (writer_ != nullptr) {
          img_.header().stamp().sec(next_sec_++);
          img_.header().stamp().nanosec(5u);
          writer_->write(&img_);
        }
      }
      std::this_thread::sleep_for(period_);
    }
  }
  std::mutex mu_;
  sensor_msgs::msg::Image img_;
  dds::DataWriter* writer_ = nullptr;
  int next_sec_;
  std::chrono::milliseconds period_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

class RecoveryTest : public ::testing::Test {
 protected:
  void SetUp() override {
    ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(component::default_qos_profiles_file()),
              "");
    dir_ = (fs::temp_directory_path() /
            ("anomnovic_recovery_" + std::to_string(getpid()) + "_" +
             ::testing::UnitTest::GetInstance()->current_test_info()->name()))
               .string();
  }
  void TearDown() override {
    if (node_) node_->deactivate();
    node_.reset();
    fs::remove_all(dir_);
  }

  // A tiny random MAE (64 px) with thresholds loose enough to give boxes; configured and
  // activated once: nothing in the tests restarts it.
  void start_node(int domain) {
    runtime::MaeConfig c = anomnovic::testing::tiny_mae_config();
    ASSERT_TRUE(anomnovic::testing::write_random_mae(c, dir_ + "/model", 3));
    component::NodeConfig n;
    n.domain_id = domain;
    n.participant_profile = std::string(qos::kParticipantLoopback);
    n.image_topic = topic_name("camera/image_raw");
    n.detections_topic = topic_name("anomnovic/detections");
    n.anomaly_topic = topic_name("anomnovic/anomaly_detections");
    n.diagnostics_topic = topic_name("diagnostics");
    n.pipeline.model_dir = dir_ + "/model";
    n.pipeline.max_detections = 8;
    n.pipeline.max_frame_width = 640;
    n.pipeline.max_frame_height = 480;
    anomnovic::testing::loose_localize(n.pipeline.localize);
    auto node = DetectorNode::configure(n, {&Processed::observe, &processed_});
    ASSERT_TRUE(node) << node.error().message;
    node_ = std::move(*node);
    ASSERT_TRUE(node_->activate());
  }

  // Every received array must be one the node processed, with its frame_id and box count.
  void expect_consistent(const std::vector<vision_msgs::msg::Detection2DArray>& got,
                         const std::string& frame_id) {
    for (const auto& m : got) {
      const int sec = m.header().stamp().sec();
      ASSERT_GE(sec, 0);
      ASSERT_LT(sec, Processed::kMaxSec);
      EXPECT_EQ(m.header().stamp().nanosec(), 5u);
      EXPECT_EQ(m.header().frame_id(), frame_id) << "sec " << sec;
      // The observer runs just after the result is handed to the publisher thread: give it a
      // moment for an array that arrived right away.
      auto& slot = processed_.count[static_cast<std::size_t>(sec)];
      wait_until([&] { return slot.load() != 0; }, 1s);
      const int c = slot.load();
      EXPECT_EQ(static_cast<int>(m.detections().size()) + 1, c)
          << "sec " << sec << ": not the processed frame's boxes (0 = never processed)";
    }
  }

  Processed processed_;
  std::unique_ptr<DetectorNode> node_;
  std::string dir_;
};

// Waits (bounded) until `sub` has received an array with `frame_id`; returns the seconds it
// took, or -1.
double wait_for_frame_id(Subscriber& sub, const std::string& frame_id,
                         std::vector<vision_msgs::msg::Detection2DArray>* all,
                         Clock::duration timeout) {
  const auto t0 = Clock::now();
  const bool ok = wait_until(
      [&] {
        const std::size_t before = all->size();
        sub.take(all);
        for (std::size_t i = before; i < all->size(); ++i) {
          if ((*all)[i].header().frame_id() == frame_id) return true;
        }
        return false;
      },
      timeout);
  return ok ? std::chrono::duration<double>(Clock::now() - t0).count() : -1.0;
}

TEST_F(RecoveryTest, CameraWriterDeletedAndRecreatedMidStreamKeepsBeingProcessed) {
  start_node(kWriterRestartDomain);
  Subscriber sub(kWriterRestartDomain);
  Camera cam(kWriterRestartDomain);
  ASSERT_NE(sub.reader, nullptr);
  ASSERT_NE(cam.writer, nullptr);
  Streamer stream(1, 30ms);
  std::vector<vision_msgs::msg::Detection2DArray> got;
  // Generation 0: the first writer. 1: that writer deleted, a new one in the same participant.
  // 2: the participant deleted (as when the camera process restarts), a new participant and
  // writer.
  for (int gen = 0; gen < 3; ++gen) {
    SCOPED_TRACE("generation " + std::to_string(gen));
    const std::string fid = "camera_gen" + std::to_string(gen);
    if (gen > 0) {
      stream.set_writer(nullptr, fid);
      if (gen == 1) {
        cam.delete_writer();
        std::this_thread::sleep_for(300ms);  // the node's reader sees the writer go
        cam.create_writer();
      } else {
        cam.replace_participant();
      }
      ASSERT_NE(cam.writer, nullptr);
    }
    const auto processed_before = node_->counters().frames_processed;
    stream.set_writer(cam.writer, fid);
    const double resume_s = wait_for_frame_id(sub, fid, &got, 15s);
    ASSERT_GE(resume_s, 0.0) << "no detections of the new writer's frames within 15 s";
    std::printf("generation %d: first detection of the new writer after %.3f s\n", gen, resume_s);
    EXPECT_LT(resume_s, 5.0);  // discovery on loopback takes 40-260 ms (dds.md 6.2)
    // The counter is bumped just after the result is handed to the publisher thread.
    EXPECT_TRUE(
        wait_until([&] { return node_->counters().frames_processed > processed_before; }, 2s));
    EXPECT_TRUE(node_->active());
  }
  stream.set_writer(nullptr, "");
  // Every array is the processed frame's, with the frame_id its generation sent.
  std::this_thread::sleep_for(200ms);
  sub.take(&got);
  for (int gen = 0; gen < 3; ++gen) {
    std::vector<vision_msgs::msg::Detection2DArray> of_gen;
    for (const auto& m : got) {
      if (m.header().frame_id() == "camera_gen" + std::to_string(gen)) of_gen.push_back(m);
    }
    EXPECT_FALSE(of_gen.empty()) << gen;
    expect_consistent(of_gen, "camera_gen" + std::to_string(gen));
  }
  EXPECT_EQ(node_->counters().publish_errors, 0u);
  EXPECT_EQ(node_->counters().rejected_total(), 0u);
}

// A camera process killed with SIGKILL (no clean-up: its participant lingers until its lease
// runs out) and a new one started: the node takes the new process's frames at once.
TEST_F(RecoveryTest, KilledCameraProcessIsReplacedWithoutRestartingTheNode) {
  start_node(kKilledPublisherDomain);
  Subscriber sub(kKilledPublisherDomain);
  ASSERT_NE(sub.reader, nullptr);
  // Frames for `anomnovic play`: two PPMs.
  fs::create_directories(dir_ + "/frames");
  for (int k = 0; k < 2; ++k) {
    const sensor_msgs::msg::Image m = make_image(160, 120, 20u + static_cast<unsigned>(k));
    std::ofstream o(dir_ + "/frames/f" + std::to_string(k) + ".ppm", std::ios::binary);
    o << "P6\n160 120\n255\n";
    o.write(reinterpret_cast<const char*>(m.data().data()),
            static_cast<std::streamsize>(m.data().size()));
  }
  const std::string domain = std::to_string(kKilledPublisherDomain);
  const std::string topic = topic_name("camera/image_raw");
  auto spawn_play = [&](const std::string& frame_id) {
    std::vector<std::string> args = {
        ANOMNOVIC_CLI_PATH, "play",     "--images", dir_ + "/frames", "--rate", "20",
        "--loop",           "--domain", domain,     "--topic",        topic,    "--loopback",
        "--frame-id",       frame_id};
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    pid_t pid = -1;
    const int rc = posix_spawn(&pid, argv[0], nullptr, nullptr, argv.data(), environ);
    return rc == 0 ? pid : -1;
  };
  std::vector<vision_msgs::msg::Detection2DArray> got;
  const pid_t first = spawn_play("killed_camera");
  ASSERT_GT(first, 0);
  const double t1 = wait_for_frame_id(sub, "killed_camera", &got, 20s);
  kill(first, SIGKILL);
  int status = 0;
  waitpid(first, &status, 0);
  ASSERT_GE(t1, 0.0) << "no detections of the first camera process within 20 s";
  EXPECT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL);
  const auto processed_at_kill = node_->counters().frames_processed;

  const pid_t second = spawn_play("new_camera");
  ASSERT_GT(second, 0);
  const double t2 = wait_for_frame_id(sub, "new_camera", &got, 20s);
  kill(second, SIGTERM);
  waitpid(second, &status, 0);
  ASSERT_GE(t2, 0.0) << "no detections of the replacement camera process within 20 s";
  std::printf("first detection: %.3f s after starting play, %.3f s after its replacement\n", t1,
              t2);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << "play did not stop on SIGTERM";
  EXPECT_TRUE(
      wait_until([&] { return node_->counters().frames_processed > processed_at_kill; }, 2s));
  EXPECT_TRUE(node_->active());
  EXPECT_EQ(node_->counters().publish_errors, 0u);
}

// A subscriber that joins while frames have been processed for a while (no reader matched the
// detections writer until then) receives detections; VOLATILE: none of a frame processed before
// it joined.
TEST_F(RecoveryTest, LateJoiningSubscriberReceivesDetections) {
  start_node(kLateJoinerDomain);
  Camera cam(kLateJoinerDomain);
  ASSERT_NE(cam.writer, nullptr);
  Streamer stream(1, 25ms);
  stream.set_writer(cam.writer, "late");
  ASSERT_TRUE(wait_until([&] { return node_->counters().frames_processed >= 20; }, 20s))
      << "the node processed " << node_->counters().frames_processed << " frames";
  const int last_before_join = processed_.last_sec.load();
  ASSERT_GT(last_before_join, 0);

  Subscriber sub(kLateJoinerDomain);
  ASSERT_NE(sub.reader, nullptr);
  std::vector<vision_msgs::msg::Detection2DArray> got;
  ASSERT_GE(wait_for_frame_id(sub, "late", &got, 15s), 0.0)
      << "the late subscriber received nothing within 15 s";
  ASSERT_TRUE(wait_until(
      [&] {
        sub.take(&got);
        return got.size() >= 10;
      },
      10s));
  stream.set_writer(nullptr, "");
  for (const auto& m : got) {
    EXPECT_GT(m.header().stamp().sec(), last_before_join)
        << "a detection of a frame processed before the subscriber joined";
  }
  expect_consistent(got, "late");
  // Consecutive arrays follow the frame order (no gap larger than the dropped frames).
  for (std::size_t i = 1; i < got.size(); ++i) {
    EXPECT_GT(got[i].header().stamp().sec(), got[i - 1].header().stamp().sec());
  }
  EXPECT_EQ(node_->counters().publish_errors, 0u);
}

// A subscriber leaves (its reader deleted; then its whole participant) and comes back, three
// times: the node keeps processing while nobody listens, and the subscriber receives the
// detections of frames processed after it returned.
TEST_F(RecoveryTest, SubscriberThatLeavesAndRejoinsReceivesDetectionsAgain) {
  start_node(kRejoinDomain);
  Camera cam(kRejoinDomain);
  Subscriber sub(kRejoinDomain);
  ASSERT_NE(cam.writer, nullptr);
  ASSERT_NE(sub.reader, nullptr);
  Streamer stream(1, 25ms);
  stream.set_writer(cam.writer, "rejoin");
  std::vector<vision_msgs::msg::Detection2DArray> got;
  ASSERT_GE(wait_for_frame_id(sub, "rejoin", &got, 15s), 0.0);
  for (int cycle = 0; cycle < 3; ++cycle) {
    SCOPED_TRACE("cycle " + std::to_string(cycle));
    // Leave: cycles 0 and 2 delete the reader, cycle 1 the participant.
    if (cycle == 1) {
      delete_participant(sub.participant);
      sub.reader = nullptr;
    } else {
      sub.delete_reader();
    }
    const auto away_from = node_->counters().frames_processed;
    ASSERT_TRUE(
        wait_until([&] { return node_->counters().frames_processed >= away_from + 10; }, 15s))
        << "the node stopped processing while no subscriber was there";
    const int last_before_rejoin = processed_.last_sec.load();
    if (cycle == 1) {
      sub.create_participant();
    } else {
      sub.create_reader();
    }
    ASSERT_NE(sub.reader, nullptr);
    std::vector<vision_msgs::msg::Detection2DArray> again;
    ASSERT_GE(wait_for_frame_id(sub, "rejoin", &again, 15s), 0.0)
        << "nothing received after rejoining";
    // GE, not GT: the frame whose processing set last_before_rejoin may still be in the writer
    // when the reader comes back (its write follows the counter update), and is then delivered
    // legitimately. Older ones would be a replay of what was published while it was away.
    for (const auto& m : again) {
      EXPECT_GE(m.header().stamp().sec(), last_before_rejoin)
          << "a detection of a frame processed while the subscriber was away";
    }
    expect_consistent(again, "rejoin");
  }
  stream.set_writer(nullptr, "");
  EXPECT_EQ(node_->counters().publish_errors, 0u);
  EXPECT_TRUE(node_->active());
}

}  // namespace
