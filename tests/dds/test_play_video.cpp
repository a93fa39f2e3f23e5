// `anomnovic play --video FILE` (dds_commands.cpp) as a process, on real Fast DDS over UDP
// loopback: a short MJPG .avi written with cv::VideoWriter is published as rgb8
// sensor_msgs/Image (looping with --frames beyond its length) and received by a best-effort
// reader in the test; a missing, undecodable or frameless file is an error naming it. Domain 225
// (inside the range test_dds_loopback/test_dds_component draw theirs from, [50, 228); no id >= 50
// is free): the topic name carries the process id, so other tests on the domain do not
// exchange samples with this one. Every wait is bounded.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <filesystem>
#include <fstream>
#include <opencv2/core.hpp>
#include <opencv2/videoio.hpp>
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "dds_test_support.hpp"
#include "run_command.hpp"
#include "sensor_msgs/msg/ImagePubSubTypes.h"

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;
using namespace anomnovic;

constexpr int kDomain = 225;
constexpr int kW = 64, kH = 48, kFrames = 8;

// Frame k of the test video: one flat colour (RGB), far apart for neighbouring k.
cv::Vec3i colour(int k) { return {30 + 25 * k, 220 - 25 * k, (k % 2) ? 60 : 180}; }

// A best-effort (play's writer is sensor data), keep-last-100 sensor_msgs/Image reader on its
// own loopback participant; reader is null if any entity could not be made.
struct ImageReader {
  explicit ImageReader(const std::string& topic) {
    p = dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
        kDomain, std::string(qos::kParticipantLoopback));
    if (p == nullptr) return;
    dds::TypeSupport type(new sensor_msgs::msg::ImagePubSubType());
    if (type.register_type(p) != ReturnCode_t::RETCODE_OK) return;
    dds::Topic* t = p->create_topic(idl::ros_topic_to_dds(topic).name, type.get_type_name(),
                                    dds::TOPIC_QOS_DEFAULT);
    if (t == nullptr) return;
    dds::Subscriber* sub = p->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
    dds::DataReaderQos rq = sub->get_default_datareader_qos();
    rq.reliability().kind = dds::BEST_EFFORT_RELIABILITY_QOS;
    rq.durability().kind = dds::VOLATILE_DURABILITY_QOS;
    rq.history().kind = dds::KEEP_LAST_HISTORY_QOS;
    rq.history().depth = 100;
    reader = sub->create_datareader(t, rq);
  }
  ~ImageReader() {
    if (p == nullptr) return;
    p->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(p);
  }
  dds::DomainParticipant* p = nullptr;
  dds::DataReader* reader = nullptr;
};

class PlayVideo : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ =
        (fs::temp_directory_path() / ("anomnovic_play_video_" + std::to_string(getpid()))).string();
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  // Writes n frames (0: none) as MJPG in .avi; false if OpenCV cannot write it.
  bool write_video(const std::string& path, int n) {
    cv::VideoWriter vw(path, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10.0, cv::Size(kW, kH));
    if (!vw.isOpened()) return false;
    for (int k = 0; k < n; ++k) {
      const cv::Vec3i c = colour(k);
      vw.write(cv::Mat(kH, kW, CV_8UC3, cv::Scalar(c[2], c[1], c[0])));  // BGR
    }
    vw.release();
    return true;
  }
  std::string play(const std::string& args) const {
    return "timeout 60 " + std::string(ANOMNOVIC_CLI_PATH) + " play " + args;
  }
  std::string dir_;
};

TEST_F(PlayVideo, FramesArriveAsRgb8InOrderAndLoop) {
  ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(component::default_qos_profiles_file()), "");
  const std::string video = dir_ + "/clip.avi";
  ASSERT_TRUE(write_video(video, kFrames)) << "cv::VideoWriter cannot write MJPG .avi here";

  const std::string topic = "/play_video_" + std::to_string(getpid()) + "/image_raw";
  ImageReader reader(topic);
  ASSERT_NE(reader.reader, nullptr);
  dds::DataReader* r = reader.reader;

  // 12 frames of an 8-frame video: plays it once and starts over.
  anomnovic::testing::RunResult res{-1, ""};
  std::thread player([&] {
    res = anomnovic::testing::run_command(play(
        "--video " + video + " --rate 20 --frames 12" + " --domain " + std::to_string(kDomain) +
        " --topic " + topic + " --loopback" + " --frame-id clip_cam --wait-match 10"));
  });
  player.join();
  ASSERT_EQ(res.exit_code, 0) << res.output;
  EXPECT_NE(res.output.find("sent 12 frames"), std::string::npos) << res.output;

  std::vector<int> index;
  sensor_msgs::msg::Image img;
  dds::SampleInfo info;
  while (r->take_next_sample(&img, &info) == ReturnCode_t::RETCODE_OK) {
    if (!info.valid_data) continue;
    ASSERT_EQ(img.width(), static_cast<std::uint32_t>(kW));
    ASSERT_EQ(img.height(), static_cast<std::uint32_t>(kH));
    ASSERT_EQ(img.encoding(), "rgb8");
    ASSERT_EQ(img.step(), static_cast<std::uint32_t>(kW * 3));
    ASSERT_EQ(img.data().size(), static_cast<std::size_t>(kW * kH * 3));
    EXPECT_EQ(img.header().frame_id(), "clip_cam");
    EXPECT_GT(img.header().stamp().sec(), 1700000000);  // wall clock at publication
    // Mean colour (MJPG is lossy) -> the nearest frame of the video.
    double m[3] = {0, 0, 0};
    for (std::size_t i = 0; i < img.data().size(); ++i) m[i % 3] += img.data()[i];
    for (double& v : m) v /= kW * kH;
    int best = -1;
    double best_d = 1e9;
    for (int k = 0; k < kFrames; ++k) {
      const cv::Vec3i c = colour(k);
      const double d =
          std::max({std::abs(m[0] - c[0]), std::abs(m[1] - c[1]), std::abs(m[2] - c[2])});
      if (d < best_d) best_d = d, best = k;
    }
    EXPECT_LT(best_d, 8.0) << "frame " << index.size() << " (R " << m[0] << " G " << m[1] << " B "
                           << m[2] << ") is no frame of the video";
    index.push_back(best);
  }
  // Best effort on loopback: allow a lost sample or two, but the order must be the video's,
  // with exactly one start-over.
  ASSERT_GE(index.size(), 10u) << "frames received: " << index.size();
  int wraps = 0;
  for (std::size_t i = 1; i < index.size(); ++i) {
    if (index[i] <= index[i - 1]) ++wraps;
  }
  EXPECT_EQ(wraps, 1) << "frames not in video order";
  EXPECT_EQ(index.front(), 0);
}

TEST_F(PlayVideo, OnePassWithoutLoop) {
  const std::string video = dir_ + "/clip.avi";
  ASSERT_TRUE(write_video(video, kFrames));
  const auto r = anomnovic::testing::run_command(
      play("--video " + video + " --rate 200 --domain " + std::to_string(kDomain) +
           " --topic /pv_" + std::to_string(getpid()) + "/x --loopback --wait-match 0"));
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("sent 8 frames"), std::string::npos) << r.output;
}

TEST_F(PlayVideo, BadFilesAreNamed) {
  const std::string missing = dir_ + "/missing.avi";
  auto r = anomnovic::testing::run_command(play("--video " + missing + " --wait-match 0"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--video " + missing + ": no such file"), std::string::npos) << r.output;

  const std::string garbage = dir_ + "/garbage.avi";
  std::ofstream(garbage) << "this is not a video file\n";
  r = anomnovic::testing::run_command(play("--video " + garbage + " --wait-match 0"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--video " + garbage + ": "), std::string::npos) << r.output;
  EXPECT_TRUE(r.output.find("cannot open") != std::string::npos ||
              r.output.find("no frames") != std::string::npos)
      << r.output;

  const std::string empty = dir_ + "/empty.avi";
  ASSERT_TRUE(write_video(empty, 0));
  r = anomnovic::testing::run_command(play("--video " + empty + " --wait-match 0"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--video " + empty + ": "), std::string::npos) << r.output;
  EXPECT_TRUE(r.output.find("cannot open") != std::string::npos ||
              r.output.find("no frames") != std::string::npos)
      << r.output;

  r = anomnovic::testing::run_command(play("--video " + dir_ + " --wait-match 0"));
  EXPECT_EQ(r.exit_code, 1) << r.output;
  EXPECT_NE(r.output.find("--video " + dir_ + ": not a regular file"), std::string::npos)
      << r.output;

  r = anomnovic::testing::run_command(play("--video " + garbage + " --images " + dir_));
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("exactly one of --images DIR, --video FILE, --workspace N"),
            std::string::npos)
      << r.output;
  r = anomnovic::testing::run_command(play("--rate 5"));
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("exactly one of --images DIR, --video FILE, --workspace N"),
            std::string::npos)
      << r.output;
  r = anomnovic::testing::run_command(play("--workspace 2 --video " + garbage));
  EXPECT_EQ(r.exit_code, 2) << r.output;
}

// play --workspace N: the synthetic workspace renderer (anomnovic-train beside anomnovic) ->
// sensor_msgs/Image frames of the rendered scenes.
TEST_F(PlayVideo, WorkspaceRendererFramesArrive) {
  ASSERT_EQ(anomnovic::testing::load_dds_profiles_once(component::default_qos_profiles_file()), "");
  ASSERT_TRUE(fs::exists(std::string(ANOMNOVIC_DATA_DIR) + "/objects/objects.json"))
      << "run tools/fetch_data.sh";
  const std::string topic = "/play_ws_" + std::to_string(getpid()) + "/image_raw";
  ImageReader reader(topic);
  ASSERT_NE(reader.reader, nullptr);
  dds::DataReader* r = reader.reader;
  const std::string ws = dir_ + "/ws";
  const auto res = anomnovic::testing::run_command(
      play("--workspace 2 --workspace-dir " + ws + " --workspace-seed 9 --workspace-args '" +
           "--resolution 160x120 --data " + ANOMNOVIC_DATA_DIR + "' --frame-id-from-file" +
           " --rate 20 --frames 6 --domain " + std::to_string(kDomain) + " --topic " + topic +
           " --loopback --wait-match 10"));
  ASSERT_EQ(res.exit_code, 0) << res.output;
  EXPECT_TRUE(fs::exists(ws + "/images/000000.png"));
  EXPECT_TRUE(fs::exists(ws + "/images/000001.png"));
  EXPECT_TRUE(fs::exists(ws + "/gt.json"));
  int got = 0;
  sensor_msgs::msg::Image img;
  dds::SampleInfo info;
  while (r->take_next_sample(&img, &info) == ReturnCode_t::RETCODE_OK) {
    if (!info.valid_data) continue;
    ++got;
    EXPECT_EQ(img.width(), 160u);
    EXPECT_EQ(img.height(), 120u);
    EXPECT_EQ(img.encoding(), "rgb8");
    const std::string id = img.header().frame_id();
    EXPECT_TRUE(id == "000000.png" || id == "000001.png") << id;
  }
  EXPECT_GE(got, 4) << res.output;
  // A renderer error (bad resolution) is reported and nothing is published.
  const auto bad = anomnovic::testing::run_command(play("--workspace 1 --workspace-dir " + dir_ +
                                                        "/ws2 --workspace-args '--resolution 0x0'" +
                                                        " --wait-match 0"));
  EXPECT_EQ(bad.exit_code, 1) << bad.output;
  EXPECT_NE(bad.output.find("--workspace: the renderer failed"), std::string::npos) << bad.output;
}

TEST(EchoWindow, NoDisplayIsAClearError) {
  const auto r = anomnovic::testing::run_command("env -u DISPLAY -u WAYLAND_DISPLAY timeout 20 " +
                                                 std::string(ANOMNOVIC_CLI_PATH) +
                                                 " echo --window --images . --timeout 1");
  EXPECT_EQ(r.exit_code, 2) << r.output;
  EXPECT_NE(r.output.find("--window: no display"), std::string::npos) << r.output;
}

}  // namespace
