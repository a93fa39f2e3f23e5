// dds_commands.cpp: `anomnovic run`, `play`, `echo` and `demo` (docs/component.md).
#include "anomnovic/component/dds_commands.hpp"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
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
#include <map>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/core/utils/logger.hpp>
#include <opencv2/highgui.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <string>
#include <thread>
#include <vector>

#include "anomnovic/component/cli.hpp"
#include "anomnovic/component/dds_node.hpp"
#include "anomnovic/component/image_io.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/component/ros_qos.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "anomnovic_msgs/msg/AnomalyDetectionsPubSubTypes.h"
#include "sensor_msgs/msg/ImagePubSubTypes.h"
#include "vision_msgs/msg/Detection2DArrayPubSubTypes.h"

namespace anomnovic::component {

namespace {

namespace dds = eprosima::fastdds::dds;
namespace fs = std::filesystem;
using eprosima::fastrtps::types::ReturnCode_t;
using namespace std::chrono_literals;

std::atomic<bool> g_stop{false};
extern "C" void on_stop_signal(int) { g_stop.store(true); }
void install_stop_handlers() {
  struct sigaction sa {};
  sa.sa_handler = on_stop_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);
}

// A participant with one publisher and one subscriber (play, echo, demo's peers).
struct Peer {
  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Subscriber* subscriber = nullptr;
  std::string error;

  Peer(int domain, const std::string& profiles_file, const std::string& profile) {
    if (std::string e =
            qos::load_profiles(profiles_file.empty() ? default_qos_profiles_file() : profiles_file);
        !e.empty()) {
      error = e;
      return;
    }
    participant = dds::DomainParticipantFactory::get_instance()->create_participant_with_profile(
        domain, profile);
    if (participant == nullptr) {
      error = "DDS: cannot create a participant on domain " + std::to_string(domain) +
              " with profile '" + profile + "'";
      return;
    }
    publisher = participant->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
    subscriber = participant->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
  }
  ~Peer() {
    if (participant == nullptr) return;
    participant->delete_contained_entities();
    dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
  }
  Peer(const Peer&) = delete;
  Peer& operator=(const Peer&) = delete;

  dds::Topic* topic(const std::string& ros_topic, dds::TypeSupport type, std::string* err) {
    const auto name = idl::ros_topic_to_dds(ros_topic);
    if (!name.ok()) {
      *err = name.error;
      return nullptr;
    }
    type.register_type(participant);
    dds::Topic* t =
        participant->create_topic(name.name, type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
    if (t == nullptr) *err = "DDS: cannot create topic " + name.name;
    return t;
  }
  dds::DataWriter* camera_writer(dds::Topic* t) {
    return publisher->create_datawriter(t, ros_sensor_data_writer_qos(*publisher));
  }
  dds::DataReader* default_reader(dds::Topic* t, int depth) {
    return subscriber->create_datareader(t, ros_default_reader_qos(*subscriber, depth));
  }
};

struct LoadedImage {
  std::string name;
  RgbImage image;
};

runtime::Expected<std::vector<LoadedImage>> load_images(const std::string& dir, const char* tag) {
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) {
    return runtime::make_error(runtime::Status::kIoError, "--images " + dir + ": not a directory");
  }
  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    const std::string n = e.path().filename().string();
    if (n.empty() || n[0] == '.' || !e.is_regular_file()) continue;
    names.push_back(n);
  }
  std::sort(names.begin(), names.end());
  std::vector<LoadedImage> out;
  for (const auto& n : names) {
    auto img = read_rgb((fs::path(dir) / n).string());
    if (!img) {
      std::fprintf(stderr, "%s: skipping %s\n", tag, img.error().message.c_str());
      continue;
    }
    out.push_back({n, std::move(*img)});
  }
  if (out.empty()) {
    return runtime::make_error(runtime::Status::kNotFound,
                               "--images " + dir + ": no readable images");
  }
  return out;
}

void set_stamp_now(sensor_msgs::msg::Image& m) {
  const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                      std::chrono::system_clock::now().time_since_epoch())
                      .count();
  m.header().stamp().sec(static_cast<std::int32_t>(ns / 1000000000));
  m.header().stamp().nanosec(static_cast<std::uint32_t>(ns % 1000000000));
}

double stamp_seconds(const builtin_interfaces::msg::Time& t) {
  return t.sec() + t.nanosec() * 1e-9;
}

double wall_seconds() {
  return std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
}

sensor_msgs::msg::Image to_message(const LoadedImage& li, const std::string& frame_id) {
  sensor_msgs::msg::Image m;
  m.header().frame_id(frame_id);
  m.height(static_cast<std::uint32_t>(li.image.height));
  m.width(static_cast<std::uint32_t>(li.image.width));
  m.encoding("rgb8");
  m.is_bigendian(0);
  m.step(static_cast<std::uint32_t>(li.image.width) * 3);
  m.data(li.image.pixels);
  return m;
}

bool wait_writer_matched(dds::DataWriter* w, double seconds) {
  const auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  while (std::chrono::steady_clock::now() < end && !g_stop.load()) {
    dds::PublicationMatchedStatus s;
    w->get_publication_matched_status(s);
    if (s.current_count > 0) return true;
    std::this_thread::sleep_for(10ms);
  }
  return false;
}

// Boxes of one Detection2DArray drawn onto an RGB image (returned as BGR for OpenCV); boxes whose
// first hypothesis scores below min_score are not drawn.
cv::Mat annotate(const RgbImage& image, const vision_msgs::msg::Detection2DArray& d,
                 double min_score) {
  cv::Mat rgb(image.height, image.width, CV_8UC3, const_cast<std::uint8_t*>(image.pixels.data()));
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  const int thick = std::max(1, image.width / 400);
  const double font = std::max(0.5, image.width / 1280.0);
  for (const auto& det : d.detections()) {
    if (!det.results().empty() && det.results()[0].hypothesis().score() < min_score) continue;
    const auto& b = det.bbox();
    const double x0 = b.center().position().x() - 0.5 * b.size_x();
    const double y0 = b.center().position().y() - 0.5 * b.size_y();
    const cv::Rect r(static_cast<int>(x0), static_cast<int>(y0),
                     std::max(1, static_cast<int>(b.size_x())),
                     std::max(1, static_cast<int>(b.size_y())));
    cv::rectangle(bgr, r, cv::Scalar(0, 0, 255), thick);
    std::string label = "?";
    if (!det.results().empty()) {
      char buf[96];
      std::snprintf(buf, sizeof(buf), "%s %.2f", det.results()[0].hypothesis().class_id().c_str(),
                    det.results()[0].hypothesis().score());
      label = buf;
    }
    cv::putText(bgr, label, cv::Point(r.x + 2, std::max(static_cast<int>(24 * font), r.y - 4)),
                cv::FONT_HERSHEY_SIMPLEX, font, cv::Scalar(0, 0, 255), thick, cv::LINE_AA);
  }
  return bgr;
}

// annotate() written as PNG.
bool write_annotated(const RgbImage& image, const vision_msgs::msg::Detection2DArray& d,
                     const std::string& path, double min_score) {
  const cv::Mat bgr = annotate(image, d, min_score);
  try {
    return cv::imwrite(path, bgr);
  } catch (const cv::Exception&) {
    return false;
  }
}

std::string one_line(const vision_msgs::msg::Detection2DArray& d) {
  char buf[160];
  std::snprintf(buf, sizeof(buf), "%d.%09u %s %zu", d.header().stamp().sec(),
                d.header().stamp().nanosec(), d.header().frame_id().c_str(), d.detections().size());
  std::string s = buf;
  for (const auto& det : d.detections()) {
    const auto& b = det.bbox();
    std::snprintf(buf, sizeof(buf), " [%.1f %.1f %.1f %.1f %s %.3f]",
                  b.center().position().x() - 0.5 * b.size_x(),
                  b.center().position().y() - 0.5 * b.size_y(), b.size_x(), b.size_y(),
                  det.results().empty() ? "?" : det.results()[0].hypothesis().class_id().c_str(),
                  det.results().empty() ? 0.0 : det.results()[0].hypothesis().score());
    s += buf;
  }
  return s;
}

// --- run ---------------------------------------------------------------------------------

struct RunArgs {
  std::string config;
  double duration_s = 0.0;
};

void print_counters(const DetectorNode& node, std::FILE* f) {
  const NodeCounters c = node.counters();
  std::fprintf(f, "frames in %llu, processed %llu, dropped %llu, rejected %llu",
               static_cast<unsigned long long>(c.frames_in),
               static_cast<unsigned long long>(c.frames_processed),
               static_cast<unsigned long long>(c.frames_dropped),
               static_cast<unsigned long long>(c.rejected_total()));
  for (int r = 1; r < kFrameRejectReasons; ++r) {
    if (c.rejected[static_cast<std::size_t>(r)] == 0) continue;
    std::fprintf(f, " (%s %llu)", to_string(static_cast<FrameReject>(r)),
                 static_cast<unsigned long long>(c.rejected[static_cast<std::size_t>(r)]));
  }
  std::fprintf(f, "\n");
}

int run_command(const RunArgs& a) {
  const char* tag = "anomnovic run";
  auto cfg = load_node_config(a.config);
  if (!cfg) {
    std::fprintf(stderr, "%s: %s\n", tag, cfg.error().message.c_str());
    return 2;
  }
  install_stop_handlers();
  auto node = DetectorNode::configure(*cfg);
  if (!node) {
    std::fprintf(stderr, "%s: %s: %s\n", tag, a.config.c_str(), node.error().message.c_str());
    return 1;
  }
  if (auto r = (*node)->activate(); !r) {
    std::fprintf(stderr, "%s: %s\n", tag, r.error().message.c_str());
    return 1;
  }
  std::fprintf(stderr, "%s: active on domain %d: %s -> %s (model %s, isa %s, %d threads)\n", tag,
               cfg->domain_id, cfg->image_topic.c_str(), cfg->detections_topic.c_str(),
               cfg->pipeline.model_dir.c_str(), kernels::to_string((*node)->pipeline().isa()),
               (*node)->pipeline().threads());
  const auto start = std::chrono::steady_clock::now();
  while (!g_stop.load()) {
    if (a.duration_s > 0 &&
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count() >=
            a.duration_s) {
      break;
    }
    std::this_thread::sleep_for(20ms);
  }
  (*node)->deactivate();
  std::fprintf(stderr, "%s: stopped: ", tag);
  print_counters(**node, stderr);
  return 0;
}

// --- play --------------------------------------------------------------------------------

struct PlayArgs {
  std::string images;
  std::string video;
  int workspace = 0;  // > 0: render this many scenes with anomnovic-train first
  std::string workspace_dir = "build/play-workspace";
  std::string workspace_args;  // extra `anomnovic-train workspace` options
  unsigned workspace_seed = 1;
  double rate = 10.0;
  bool loop = false;
  int frames = 0;
  std::string topic = "/camera/image_raw";
  int domain = 0;
  std::string frame_id = "camera";
  bool frame_id_from_file = false;
  bool loopback = false;
  std::string qos_file;
  double wait_match_s = 10.0;
};

// A video file read frame by frame with OpenCV's VideoCapture (any container/codec the
// installed OpenCV can decode), each frame converted to rgb8.
class VideoSource {
 public:
  // Opens the file and reads the first frame, so that a file that cannot be decoded or has no
  // frames fails before any DDS entity is created.
  std::string open(const std::string& path) {
    path_ = path;
    std::error_code ec;
    if (!fs::is_regular_file(path, ec)) {
      return "--video " + path + ": " +
             (fs::exists(path, ec) ? "not a regular file" : "no such file");
    }
    if (!reopen()) return "--video " + path + ": cannot open (not a video OpenCV can decode)";
    if (!read_raw()) return "--video " + path + ": no frames (nothing could be decoded)";
    have_pending_ = true;
    return "";
  }
  // The next frame as rgb8 into *out; at the end with loop, starts over. False at the end.
  bool next(bool loop, cv::Mat* out) {
    if (!have_pending_ && !read_raw()) {
      if (!loop || !reopen() || !read_raw()) return false;
    }
    have_pending_ = false;
    if (bgr_.channels() == 1) {
      cv::cvtColor(bgr_, *out, cv::COLOR_GRAY2RGB);
    } else if (bgr_.channels() == 4) {
      cv::cvtColor(bgr_, *out, cv::COLOR_BGRA2RGB);
    } else {
      cv::cvtColor(bgr_, *out, cv::COLOR_BGR2RGB);
    }
    return true;
  }

 private:
  bool reopen() {
    cap_.release();
    // OpenCV logs every backend that fails to open the file; our message says it once.
    const auto level = cv::utils::logging::setLogLevel(cv::utils::logging::LOG_LEVEL_SILENT);
    const bool ok = cap_.open(path_) && cap_.isOpened();
    cv::utils::logging::setLogLevel(level);
    return ok;
  }
  bool read_raw() { return cap_.read(bgr_) && !bgr_.empty() && bgr_.depth() == CV_8U; }
  std::string path_;
  cv::VideoCapture cap_;
  cv::Mat bgr_;
  bool have_pending_ = false;
};

// `play --workspace N`: renders N synthetic workspace scenes with `anomnovic-train workspace
// --split test` (beside this executable) into `a.workspace_dir` (resumable: scenes already there
// are kept) and returns the images folder to play; "" after reporting an error.
std::string render_workspace(const PlayArgs& a, const char* tag) {
  const std::string exe = executable_dir() + "/anomnovic-train";
  std::error_code ec;
  if (!fs::is_regular_file(exe, ec)) {
    std::fprintf(stderr, "%s: --workspace: %s not found (built with the training tools?)\n", tag,
                 exe.c_str());
    return {};
  }
  const std::string cmd =
      "'" + exe + "' workspace --split test --count " + std::to_string(a.workspace) + " --seed " +
      std::to_string(a.workspace_seed) + " --out '" + a.workspace_dir + "' " + a.workspace_args;
  std::fprintf(stderr, "%s: rendering: %s\n", tag, cmd.c_str());
  const int rc = std::system(cmd.c_str());
  if (rc != 0) {
    std::fprintf(stderr, "%s: --workspace: the renderer failed (status %d)\n", tag, rc);
    return {};
  }
  return (fs::path(a.workspace_dir) / "images").string();
}

int play_command(const PlayArgs& a_in) {
  const char* tag = "anomnovic play";
  PlayArgs a = a_in;
  const int sources = int(!a.images.empty()) + int(!a.video.empty()) + int(a.workspace > 0);
  if (sources != 1) {
    std::fprintf(stderr, "%s: expected exactly one of --images DIR, --video FILE, --workspace N\n",
                 tag);
    return 2;
  }
  if (a.workspace > 0) {
    a.images = render_workspace(a, tag);
    if (a.images.empty()) return 1;
  }
  if (!(a.rate > 0.0)) {
    std::fprintf(stderr, "%s: --rate: expected > 0, got %g\n", tag, a.rate);
    return 2;
  }
  if (!a.video.empty() && a.frame_id_from_file) {
    std::fprintf(stderr, "%s: --frame-id-from-file: only with --images\n", tag);
    return 2;
  }
  runtime::Expected<std::vector<LoadedImage>> images = std::vector<LoadedImage>{};
  VideoSource video;
  if (a.video.empty()) {
    images = load_images(a.images, tag);
    if (!images) {
      std::fprintf(stderr, "%s: %s\n", tag, images.error().message.c_str());
      return 1;
    }
  } else if (std::string e = video.open(a.video); !e.empty()) {
    std::fprintf(stderr, "%s: %s\n", tag, e.c_str());
    return 1;
  }
  install_stop_handlers();
  Peer peer(a.domain, a.qos_file,
            std::string(a.loopback ? qos::kParticipantLoopback : qos::kParticipant));
  if (!peer.error.empty()) {
    std::fprintf(stderr, "%s: %s\n", tag, peer.error.c_str());
    return 1;
  }
  std::string err;
  dds::Topic* t =
      peer.topic(a.topic, dds::TypeSupport(new sensor_msgs::msg::ImagePubSubType()), &err);
  if (t == nullptr) {
    std::fprintf(stderr, "%s: --topic %s: %s\n", tag, a.topic.c_str(), err.c_str());
    return 2;
  }
  dds::DataWriter* w = peer.camera_writer(t);
  if (w == nullptr) {
    std::fprintf(stderr, "%s: DDS: cannot create the image writer\n", tag);
    return 1;
  }
  if (!wait_writer_matched(w, a.wait_match_s)) {
    std::fprintf(stderr, "%s: no subscriber on %s within %.0f s; publishing anyway\n", tag,
                 a.topic.c_str(), a.wait_match_s);
  }
  const auto period = std::chrono::duration<double>(1.0 / a.rate);
  auto next = std::chrono::steady_clock::now();
  int sent = 0;
  cv::Mat rgb;
  for (std::size_t i = 0; !g_stop.load(); ++i) {
    if (a.frames > 0 && sent >= a.frames) break;
    sensor_msgs::msg::Image m;
    if (!a.video.empty()) {
      if (!video.next(a.loop || a.frames > 0, &rgb)) break;
      m.header().frame_id(a.frame_id);
      m.height(static_cast<std::uint32_t>(rgb.rows));
      m.width(static_cast<std::uint32_t>(rgb.cols));
      m.encoding("rgb8");
      m.is_bigendian(0);
      m.step(static_cast<std::uint32_t>(rgb.cols) * 3);
      std::vector<std::uint8_t> px(static_cast<std::size_t>(rgb.cols) * rgb.rows * 3);
      for (int y = 0; y < rgb.rows; ++y) {
        std::memcpy(px.data() + static_cast<std::size_t>(y) * rgb.cols * 3, rgb.ptr(y),
                    static_cast<std::size_t>(rgb.cols) * 3);
      }
      m.data(std::move(px));
    } else {
      if (i == images->size()) {
        if (!a.loop && a.frames == 0) break;
        i = 0;
      }
      const LoadedImage& li = (*images)[i];
      m = to_message(li, a.frame_id_from_file ? li.name : a.frame_id);
    }
    std::this_thread::sleep_until(next);
    next += std::chrono::duration_cast<std::chrono::steady_clock::duration>(period);
    set_stamp_now(m);
    w->write(&m);
    ++sent;
  }
  std::fprintf(stderr, "%s: sent %d frames on %s\n", tag, sent, a.topic.c_str());
  return 0;
}

// --- echo --------------------------------------------------------------------------------

struct EchoArgs {
  std::string topic = "/anomnovic/detections";
  int domain = 0;
  bool window = false;  // show the annotated images in a window (with --images)
  std::string out;
  std::string images;
  int count = 0;
  double timeout_s = 0.0;
  bool loopback = false;
  std::string qos_file;
  double min_score = 0.1;  // boxes drawn (printed lines keep every box)
};

int echo_command(const EchoArgs& a) {
  const char* tag = "anomnovic echo";
  if ((a.out.empty() && !a.window) != a.images.empty()) {
    std::fprintf(stderr,
                 "%s: --images goes with --out DIR and/or --window (draw onto DIR/<frame_id>)\n",
                 tag);
    return 2;
  }
  const char* kWindow = "anomnovic echo";
  if (a.window) {
    const char* display = std::getenv("DISPLAY");
    const char* wayland = std::getenv("WAYLAND_DISPLAY");
    if ((display == nullptr || *display == '\0') && (wayland == nullptr || *wayland == '\0')) {
      std::fprintf(stderr, "%s: --window: no display (DISPLAY and WAYLAND_DISPLAY are unset)\n",
                   tag);
      return 2;
    }
    try {
      cv::namedWindow(kWindow, cv::WINDOW_NORMAL);
    } catch (const cv::Exception& e) {
      std::fprintf(stderr, "%s: --window: cannot open a window: %s\n", tag, e.what());
      return 2;
    }
  }
  if (!a.out.empty()) {
    std::error_code ec;
    fs::create_directories(a.out, ec);
    if (!fs::is_directory(a.out, ec)) {
      std::fprintf(stderr, "%s: --out %s: cannot create directory\n", tag, a.out.c_str());
      return 1;
    }
  }
  install_stop_handlers();
  Peer peer(a.domain, a.qos_file,
            std::string(a.loopback ? qos::kParticipantLoopback : qos::kParticipant));
  if (!peer.error.empty()) {
    std::fprintf(stderr, "%s: %s\n", tag, peer.error.c_str());
    return 1;
  }
  std::string err;
  dds::Topic* t = peer.topic(
      a.topic, dds::TypeSupport(new vision_msgs::msg::Detection2DArrayPubSubType()), &err);
  if (t == nullptr) {
    std::fprintf(stderr, "%s: --topic %s: %s\n", tag, a.topic.c_str(), err.c_str());
    return 2;
  }
  dds::DataReader* r = peer.default_reader(t, 10);
  if (r == nullptr) {
    std::fprintf(stderr, "%s: DDS: cannot create the reader\n", tag);
    return 1;
  }
  int got = 0;
  auto last = std::chrono::steady_clock::now();
  vision_msgs::msg::Detection2DArray d;
  dds::SampleInfo info;
  while (!g_stop.load() && (a.count == 0 || got < a.count)) {
    if (a.timeout_s > 0 &&
        std::chrono::duration<double>(std::chrono::steady_clock::now() - last).count() >
            a.timeout_s) {
      break;
    }
    if (!r->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 100000000))) continue;
    while (r->take_next_sample(&d, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      last = std::chrono::steady_clock::now();
      ++got;
      std::printf("%s\n", one_line(d).c_str());
      std::fflush(stdout);
      if (!a.images.empty()) {
        const fs::path src = fs::path(a.images) / d.header().frame_id();
        auto img = read_rgb(src.string());
        if (!img) {
          std::fprintf(stderr, "%s: no image for frame_id '%s': %s\n", tag,
                       d.header().frame_id().c_str(), img.error().message.c_str());
        } else {
          if (!a.out.empty()) {
            const std::string dst = (fs::path(a.out) / (src.stem().string() + ".png")).string();
            if (!write_annotated(*img, d, dst, a.min_score)) {
              std::fprintf(stderr, "%s: %s: cannot write PNG\n", tag, dst.c_str());
            }
          }
          if (a.window) {
            cv::imshow(kWindow, annotate(*img, d, a.min_score));
            cv::waitKey(1);
          }
        }
      }
      if (a.count > 0 && got >= a.count) break;
    }
  }
  return 0;
}

// --- demo --------------------------------------------------------------------------------

struct DemoArgs {
  std::string model = "models/workspace-mae-s";
  std::string images;
  std::string out = "build/demo";
  int frames = 100;
  double rate = 10.0;
  int threads = 1;
  std::string cpus;
  int domain = -1;
  int max_detections = 32;
  std::string localize;    // thresholds JSON; empty: <model>/localize.json
  double min_score = 0.1;  // boxes drawn on the annotated frames (latency.json counts all)
};

struct Series {
  std::vector<double> v;
  double q(double p) const {
    if (v.empty()) return 0.0;
    std::vector<double> s = v;
    std::sort(s.begin(), s.end());
    const std::size_t k = std::min(
        s.size() - 1, static_cast<std::size_t>(p * static_cast<double>(s.size() - 1) + 0.5));
    return s[k];
  }
};

int demo_command(const DemoArgs& a) {
  const char* tag = "anomnovic demo";
  std::error_code ec;
  if (!fs::is_regular_file(fs::path(a.model) / "config.json", ec)) {
    std::fprintf(stderr,
                 "%s: --model %s: no MAE model there (config.json missing). The shipped "
                 "workspace model (models/workspace-mae-s) is not in this checkout yet; pass "
                 "--model DIR with any MAE model directory (config.json + model.safetensors).\n",
                 tag, a.model.c_str());
    return 1;
  }
  if (a.images.empty()) {
    std::fprintf(stderr, "%s: --images DIR: required (a folder of frames to play)\n", tag);
    return 2;
  }
  if (a.frames < 1 || !(a.rate > 0.0)) {
    std::fprintf(stderr, "%s: --frames >= 1 and --rate > 0 expected, got %d and %g\n", tag,
                 a.frames, a.rate);
    return 2;
  }
  auto images = load_images(a.images, tag);
  if (!images) {
    std::fprintf(stderr, "%s: %s\n", tag, images.error().message.c_str());
    return 1;
  }
  fs::create_directories(a.out, ec);
  if (!fs::is_directory(a.out, ec)) {
    std::fprintf(stderr, "%s: --out %s: cannot create directory\n", tag, a.out.c_str());
    return 1;
  }
  install_stop_handlers();
  NodeConfig cfg;
  cfg.domain_id = a.domain >= 0 ? a.domain : 100 + static_cast<int>(getpid() % 100);
  cfg.participant_profile = std::string(qos::kParticipantLoopback);
  cfg.pipeline.model_dir = a.model;
  if (auto lc =
          a.localize.empty() ? model_localize_config(a.model) : load_localize_config(a.localize);
      !lc) {
    std::fprintf(stderr, "%s: %s %s: %s\n", tag, a.localize.empty() ? "--model" : "--localize",
                 a.localize.empty() ? a.model.c_str() : a.localize.c_str(),
                 lc.error().message.c_str());
    return 1;
  } else {
    cfg.pipeline.localize = *lc;
  }
  cfg.pipeline.threads = a.threads;
  cfg.pipeline.max_detections = a.max_detections;
  if (!a.cpus.empty() && !runtime::parse_cpu_list(a.cpus, &cfg.pipeline.cpus)) {
    std::fprintf(stderr, "%s: --cpus: expected a list like 0,1 or 0-1, got '%s'\n", tag,
                 a.cpus.c_str());
    return 2;
  }
  int max_w = 1, max_h = 1;
  for (const auto& li : *images) {
    max_w = std::max(max_w, li.image.width);
    max_h = std::max(max_h, li.image.height);
  }
  cfg.pipeline.max_frame_width = max_w;
  cfg.pipeline.max_frame_height = max_h;
  auto node = DetectorNode::configure(cfg);
  if (!node) {
    std::fprintf(stderr, "%s: %s\n", tag, node.error().message.c_str());
    return 1;
  }
  Peer peer(cfg.domain_id, "", std::string(qos::kParticipantLoopback));
  if (!peer.error.empty()) {
    std::fprintf(stderr, "%s: %s\n", tag, peer.error.c_str());
    return 1;
  }
  std::string err;
  dds::Topic* it =
      peer.topic(cfg.image_topic, dds::TypeSupport(new sensor_msgs::msg::ImagePubSubType()), &err);
  dds::Topic* dt =
      peer.topic(cfg.detections_topic,
                 dds::TypeSupport(new vision_msgs::msg::Detection2DArrayPubSubType()), &err);
  dds::Topic* at =
      peer.topic(cfg.anomaly_topic,
                 dds::TypeSupport(new anomnovic_msgs::msg::AnomalyDetectionsPubSubType()), &err);
  if (!it || !dt || !at) {
    std::fprintf(stderr, "%s: %s\n", tag, err.c_str());
    return 1;
  }
  dds::DataWriter* w = peer.camera_writer(it);
  dds::DataReader* dr = peer.default_reader(dt, 100);
  dds::DataReader* ar = peer.default_reader(at, 100);
  if (!w || !dr || !ar) {
    std::fprintf(stderr, "%s: DDS: cannot create the demo's writer / readers\n", tag);
    return 1;
  }
  if (auto r = (*node)->activate(); !r) {
    std::fprintf(stderr, "%s: %s\n", tag, r.error().message.c_str());
    return 1;
  }
  std::fprintf(stderr,
               "%s: domain %d (loopback), model %s (isa %s, %d threads), %zu images, %d "
               "frames at %g Hz\n",
               tag, cfg.domain_id, a.model.c_str(), kernels::to_string((*node)->pipeline().isa()),
               (*node)->pipeline().threads(), images->size(), a.frames, a.rate);
  if (!wait_writer_matched(w, 10.0)) {
    std::fprintf(stderr, "%s: the component's camera reader did not match within 10 s\n", tag);
    return 1;
  }
  // Let the detections readers match too (reliable, so nothing is lost once matched).
  std::this_thread::sleep_for(300ms);

  std::map<std::string, vision_msgs::msg::Detection2DArray> last_by_frame;
  Series pre, mae, loc, node_total, e2e;
  int n_det_msgs = 0;
  auto drain = [&] {
    vision_msgs::msg::Detection2DArray d;
    anomnovic_msgs::msg::AnomalyDetections an;
    dds::SampleInfo info;
    while (dr->take_next_sample(&d, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      e2e.v.push_back((wall_seconds() - stamp_seconds(d.header().stamp())) * 1e3);
      last_by_frame[d.header().frame_id()] = d;
      ++n_det_msgs;
    }
    while (ar->take_next_sample(&an, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      pre.v.push_back(an.preprocess_ms());
      mae.v.push_back(an.mae_ms());
      loc.v.push_back(an.localize_ms());
      node_total.v.push_back(an.total_ms());
    }
  };
  const auto period = std::chrono::duration<double>(1.0 / a.rate);
  auto next = std::chrono::steady_clock::now();
  int sent = 0;
  for (int k = 0; k < a.frames && !g_stop.load(); ++k) {
    const LoadedImage& li = (*images)[static_cast<std::size_t>(k) % images->size()];
    sensor_msgs::msg::Image m = to_message(li, li.name);
    while (std::chrono::steady_clock::now() < next) {
      drain();
      std::this_thread::sleep_for(1ms);
    }
    next += std::chrono::duration_cast<std::chrono::steady_clock::duration>(period);
    set_stamp_now(m);
    w->write(&m);
    ++sent;
  }
  // Drain: until every frame the component took is processed, dropped or rejected, and the
  // detections have arrived (bounded: 10 s).
  const auto end = std::chrono::steady_clock::now() + 10s;
  while (std::chrono::steady_clock::now() < end && !g_stop.load()) {
    drain();
    const NodeCounters c = (*node)->counters();
    if (c.frames_processed + c.frames_dropped + c.rejected_total() >= c.frames_in &&
        static_cast<std::uint64_t>(n_det_msgs) >= c.frames_processed &&
        pre.v.size() >= c.frames_processed) {
      break;
    }
    std::this_thread::sleep_for(5ms);
  }
  (*node)->deactivate();
  const NodeCounters c = (*node)->counters();

  int written = 0;
  for (const auto& li : *images) {
    auto itd = last_by_frame.find(li.name);
    if (itd == last_by_frame.end()) continue;
    const std::string dst =
        (fs::path(a.out) / (fs::path(li.name).stem().string() + ".png")).string();
    if (write_annotated(li.image, itd->second, dst, a.min_score)) ++written;
  }
  nlohmann::json j;
  j["model"] = a.model;
  j["isa"] = kernels::to_string((*node)->pipeline().isa());
  j["threads"] = (*node)->pipeline().threads();
  j["frames_sent"] = sent;
  j["frames_in"] = c.frames_in;
  j["frames_processed"] = c.frames_processed;
  j["frames_dropped"] = c.frames_dropped;
  j["frames_rejected"] = c.rejected_total();
  j["detection_messages"] = n_det_msgs;
  std::printf("%-34s %9s %9s %9s %7s\n", "stage (ms)", "p50", "p90", "p99", "n");
  const std::pair<const char*, const Series*> rows[] = {
      {"preprocess", &pre},
      {"mae", &mae},
      {"localize", &loc},
      {"component (received -> written)", &node_total},
      {"end to end (stamp -> echo)", &e2e}};
  for (const auto& [name, s] : rows) {
    j["latency_ms"][name] = {
        {"p50", s->q(0.5)}, {"p90", s->q(0.9)}, {"p99", s->q(0.99)}, {"n", s->v.size()}};
    std::printf("%-34s %9.3f %9.3f %9.3f %7zu\n", name, s->q(0.5), s->q(0.9), s->q(0.99),
                s->v.size());
  }
  std::printf(
      "frames sent %d, component in %llu, processed %llu, dropped %llu, rejected %llu; "
      "%d annotated frames in %s\n",
      sent, static_cast<unsigned long long>(c.frames_in),
      static_cast<unsigned long long>(c.frames_processed),
      static_cast<unsigned long long>(c.frames_dropped),
      static_cast<unsigned long long>(c.rejected_total()), written, a.out.c_str());
  const std::string jpath = (fs::path(a.out) / "latency.json").string();
  std::ofstream(jpath) << j.dump(2) << "\n";
  if (c.frames_processed == 0) {
    std::fprintf(stderr, "%s: no frame was processed\n", tag);
    return 1;
  }
  return 0;
}

// --domain, --loopback, --qos-profiles: where play and echo talk.
void add_peer_options(CLI::App* cmd, int* domain, bool* loopback, std::string* qos_file) {
  cmd->add_option("--domain", *domain, "DDS domain id");
  cmd->add_flag("--loopback", *loopback, "UDP on 127.0.0.1 only");
  cmd->add_option("--qos-profiles", *qos_file, "Fast DDS XML profiles file");
}

}  // namespace

void add_dds_commands(CLI::App* app, int* exit_code) {
  auto* run = app->add_subcommand("run", "The DDS component: sensor_msgs/Image -> detections");
  auto ra = std::make_shared<RunArgs>();
  run->add_option("--config", ra->config, "YAML config file (docs/component.md)")->required();
  run->add_option("--duration", ra->duration_s, "stop after this many seconds (0: until signal)");
  run->callback([ra, exit_code] { *exit_code = run_command(*ra); });

  auto* play = app->add_subcommand(
      "play", "Publish a folder of images or a video file as sensor_msgs/Image");
  auto pa = std::make_shared<PlayArgs>();
  play->add_option("--images", pa->images, "folder of images");
  play->add_option("--video", pa->video, "video file (OpenCV VideoCapture), instead of --images");
  play->add_option("--workspace", pa->workspace,
                   "render N synthetic workspace scenes (anomnovic-train workspace) and play them");
  play->add_option("--workspace-dir", pa->workspace_dir, "where --workspace renders (resumable)");
  play->add_option("--workspace-seed", pa->workspace_seed, "renderer seed for --workspace");
  play->add_option("--workspace-args", pa->workspace_args,
                   "more renderer options, e.g. \"--resolution 640x480 --data data\"");
  play->add_option("--rate", pa->rate, "frames per second");
  play->add_flag("--loop", pa->loop, "start over at the end");
  play->add_option("--frames", pa->frames, "stop after N frames (loops as needed; 0: one pass)");
  play->add_option("--topic", pa->topic, "ROS topic");
  play->add_option("--frame-id", pa->frame_id, "header.frame_id");
  play->add_flag("--frame-id-from-file", pa->frame_id_from_file,
                 "header.frame_id = the image's file name (echo --images draws on it)");
  play->add_option("--wait-match", pa->wait_match_s, "seconds to wait for a subscriber");
  add_peer_options(play, &pa->domain, &pa->loopback, &pa->qos_file);
  play->callback([pa, exit_code] { *exit_code = play_command(*pa); });

  auto* echo = app->add_subcommand("echo", "Print detections, or draw them onto the images");
  auto ea = std::make_shared<EchoArgs>();
  echo->add_option("--topic", ea->topic, "ROS topic");
  echo->add_option("--out", ea->out, "folder for annotated images (with --images)");
  echo->add_flag("--window", ea->window, "show the annotated images in a window (with --images)");
  echo->add_option("--images", ea->images, "folder holding the images named by frame_id");
  echo->add_option("--count", ea->count, "exit after N messages");
  echo->add_option("--timeout", ea->timeout_s, "exit after S seconds without a message");
  echo->add_option("--min-score", ea->min_score,
                   "draw only boxes scored at least this (the printed lines have every box)")
      ->capture_default_str();
  add_peer_options(echo, &ea->domain, &ea->loopback, &ea->qos_file);
  echo->callback([ea, exit_code] { *exit_code = echo_command(*ea); });

  auto* demo = app->add_subcommand("demo", "play -> run -> echo in one process on loopback");
  auto da = std::make_shared<DemoArgs>();
  demo->add_option("--model", da->model, "MAE model directory");
  demo->add_option("--images", da->images, "folder of frames");
  demo->add_option("--out", da->out, "folder for annotated frames and latency.json");
  demo->add_option("--frames", da->frames, "frames to publish");
  demo->add_option("--rate", da->rate, "frames per second");
  demo->add_option("--threads", da->threads, "MAE workers including the processing thread");
  demo->add_option("--cpus", da->cpus, "pin the workers, e.g. 0-1");
  demo->add_option("--domain", da->domain, "DDS domain id (default: 100 + pid % 100)");
  demo->add_option("--max-detections", da->max_detections, "boxes per frame");
  demo->add_option("--localize", da->localize,
                   "localization thresholds JSON (default: the model's localize.json; e.g. its "
                   "localize-plain.json for one MAE pass per frame)");
  demo->add_option("--min-score", da->min_score, "draw only boxes scored at least this")
      ->capture_default_str();
  demo->callback([da, exit_code] { *exit_code = demo_command(*da); });
}

}  // namespace anomnovic::component
