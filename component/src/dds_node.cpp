// dds_node.cpp: see dds_node.hpp.
#include "anomnovic/component/dds_node.hpp"

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastcdr/exceptions/NotEnoughMemoryException.h>
#include <pthread.h>

#include <algorithm>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/Topic.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <filesystem>
#include <mutex>
#include <optional>
#include <thread>
#include <vector>

#include "anomnovic/component/latency_budget.hpp"
#include "anomnovic/idl/ros_names.hpp"
#include "anomnovic/qos/qos.hpp"
#include "diagnostic_msgs/msg/DiagnosticArrayPubSubTypes.h"
#include "local/BoundedImagePubSubTypes.h"

namespace anomnovic::component {

namespace dds = eprosima::fastdds::dds;
using eprosima::fastrtps::types::ReturnCode_t;
using runtime::Status;

const char* default_qos_profiles_file() noexcept { return ANOMNOVIC_DEFAULT_QOS_PROFILES_FILE; }

const char* to_string(HealthState s) noexcept {
  switch (s) {
    case HealthState::kOk:
      return "OK";
    case HealthState::kDegraded:
      return "DEGRADED";
    case HealthState::kStale:
      return "STALE";
  }
  return "?";
}

std::uint64_t NodeCounters::rejected_total() const noexcept {
  std::uint64_t n = 0;
  for (std::size_t i = 1; i < rejected.size(); ++i) n += rejected[i];
  return n;
}

namespace {

using Clock = std::chrono::steady_clock;

std::int64_t now_ns() noexcept {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now().time_since_epoch())
      .count();
}

// One processed frame as the writers serialize it: no owning members, so writing it
// allocates nothing.
struct OutSample {
  std::int32_t sec = 0;
  std::uint32_t nanosec = 0;
  const char* frame_id = "";
  const Detections* dets = nullptr;
  float total_ms = 0.0f;
};

constexpr std::uint32_t kFrameIdMax = 256;     // BoundedImage.idl's frame_id bound
constexpr std::uint32_t kPerDetection = 1024;  // >= serialized size of one detection
constexpr std::uint32_t kFixedPart = 1024;     // header, lengths, times, alignment

// Write-only TopicDataTypes that serialize an OutSample into exactly the CDR of the generated
// vision_msgs::msg::Detection2DArray / anomnovic_msgs::msg::AnomalyDetections (same field order
// and alignment; the DDS tests decode them with the generated types).
class OutSampleType : public dds::TopicDataType {
 public:
  OutSampleType(const char* name, int max_detections) {
    setName(name);
    m_typeSize = kFixedPart + kPerDetection * static_cast<std::uint32_t>(max_detections) + 4;
    m_isGetKeyDefined = false;
  }
  bool serialize(void* data, eprosima::fastrtps::rtps::SerializedPayload_t* payload) override {
    const OutSample& s = *static_cast<const OutSample*>(data);
    eprosima::fastcdr::FastBuffer fb(reinterpret_cast<char*>(payload->data), payload->max_size);
    eprosima::fastcdr::Cdr ser(fb, eprosima::fastcdr::Cdr::DEFAULT_ENDIAN,
                               eprosima::fastcdr::Cdr::DDS_CDR);
    payload->encapsulation =
        ser.endianness() == eprosima::fastcdr::Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
    try {
      ser.serialize_encapsulation();
      write_body(ser, s);
    } catch (eprosima::fastcdr::exception::NotEnoughMemoryException&) {
      return false;
    }
    payload->length = static_cast<std::uint32_t>(ser.getSerializedDataLength());
    return true;
  }
  // The node only writes these types; its readers use the generated types.
  bool deserialize(eprosima::fastrtps::rtps::SerializedPayload_t*, void*) override { return false; }
  std::function<std::uint32_t()> getSerializedSizeProvider(void*) override {
    const std::uint32_t size = m_typeSize;
    return [size]() { return size; };
  }
  void* createData() override { return new OutSample(); }
  void deleteData(void* data) override { delete static_cast<OutSample*>(data); }
  bool getKey(void*, eprosima::fastrtps::rtps::InstanceHandle_t*, bool) override { return false; }

 protected:
  virtual void write_body(eprosima::fastcdr::Cdr& ser, const OutSample& s) = 0;
  static void header(eprosima::fastcdr::Cdr& ser, const OutSample& s) {
    ser.serialize(s.sec);
    ser.serialize(s.nanosec);
    ser.serialize(s.frame_id);
  }
};

class Detection2DArrayOutType final : public OutSampleType {
 public:
  explicit Detection2DArrayOutType(int max_detections)
      : OutSampleType("vision_msgs::msg::dds_::Detection2DArray_", max_detections) {}

 private:
  void write_body(eprosima::fastcdr::Cdr& ser, const OutSample& s) override {
    static const double kZeroCovariance[36] = {};
    header(ser, s);                                            // Detection2DArray.header
    ser.serialize(static_cast<std::uint32_t>(s.dets->count));  // detections
    for (int i = 0; i < s.dets->count; ++i) {
      const Box& b = s.dets->boxes[static_cast<std::size_t>(i)];
      header(ser, s);  // Detection2D.header
      // class_id: the classifier's noun and score = exp(0.14 * log-prob) * anomaly score
      // (detection_score); else "object" and the anomaly score (class-agnostic, or a box
      // beyond the classifier's max_crops).
      const char* class_id = "object";
      float score = b.score;
      if (i < s.dets->classified && s.dets->classes[static_cast<std::size_t>(i)].count > 0) {
        const NounResult& n = s.dets->classes[static_cast<std::size_t>(i)].best();
        class_id = n.noun;
        score = detection_score(n.score, b.score);
      }
      ser.serialize(static_cast<std::uint32_t>(1));         // results: one hypothesis
      ser.serialize(class_id);                              // hypothesis.class_id
      ser.serialize(static_cast<double>(score));            // hypothesis.score
      for (int k = 0; k < 6; ++k) ser.serialize(0.0);       // pose.position xyz, orientation xyz
      ser.serialize(1.0);                                   // orientation.w
      ser.serializeArray(kZeroCovariance, 36);              // pose.covariance
      ser.serialize(static_cast<double>(b.x) + 0.5 * b.w);  // bbox.center.position.x
      ser.serialize(static_cast<double>(b.y) + 0.5 * b.h);  // bbox.center.position.y
      ser.serialize(0.0);                                   // bbox.center.theta
      ser.serialize(static_cast<double>(b.w));              // bbox.size_x
      ser.serialize(static_cast<double>(b.h));              // bbox.size_y
      ser.serialize("");                                    // id
    }
  }
};

class AnomalyDetectionsOutType final : public OutSampleType {
 public:
  explicit AnomalyDetectionsOutType(int max_detections)
      : OutSampleType("anomnovic_msgs::msg::dds_::AnomalyDetections_", max_detections) {}

 private:
  void write_body(eprosima::fastcdr::Cdr& ser, const OutSample& s) override {
    header(ser, s);
    ser.serialize(static_cast<std::uint32_t>(s.dets->frame_width));
    ser.serialize(static_cast<std::uint32_t>(s.dets->frame_height));
    ser.serialize(static_cast<std::uint32_t>(s.dets->count));
    for (int i = 0; i < s.dets->count; ++i) {
      const Box& b = s.dets->boxes[static_cast<std::size_t>(i)];
      ser.serialize(static_cast<double>(b.x) + 0.5 * b.w);
      ser.serialize(static_cast<double>(b.y) + 0.5 * b.h);
      ser.serialize(0.0);
      ser.serialize(static_cast<double>(b.w));
      ser.serialize(static_cast<double>(b.h));
      if (i < s.dets->classified && s.dets->classes[static_cast<std::size_t>(i)].count > 0) {
        const NounResult& n = s.dets->classes[static_cast<std::size_t>(i)].best();
        ser.serialize(n.noun);                             // noun
        ser.serialize(n.score);                            // novic_log_prob
        ser.serialize(b.score);                            // anomaly_score
        ser.serialize(detection_score(n.score, b.score));  // score
      } else {
        ser.serialize("");       // noun: not classified
        ser.serialize(0.0f);     // novic_log_prob
        ser.serialize(b.score);  // anomaly_score
        ser.serialize(b.score);  // score (class-agnostic: the anomaly score)
      }
    }
    const StageTimes& t = s.dets->times;
    ser.serialize(t.preprocess_ms);
    ser.serialize(t.mae_ms);
    ser.serialize(t.localize_ms);
    ser.serialize(t.crops_ms);                 // 0 without a classifier
    ser.serialize(t.tower_ms + t.decoder_ms);  // classify_ms: tower + decoder
    ser.serialize(s.total_ms);
  }
};

constexpr std::uint32_t kIndexMask = 3u;
constexpr std::uint32_t kFresh = 4u;  // the slot in `latest` holds a frame not yet taken
constexpr std::uint32_t kStop = 8u;   // the processing thread is asked to stop
constexpr int kRing = 1024;           // latency samples kept

float percentile(std::vector<float>& v, double q) {
  if (v.empty()) return 0.0f;
  const std::size_t k =
      std::min(v.size() - 1, static_cast<std::size_t>(q * static_cast<double>(v.size() - 1) + 0.5));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(k), v.end());
  return v[k];
}

}  // namespace

struct DetectorNode::Impl : public dds::DataReaderListener {
  NodeConfig cfg;
  FrameObserver observer;
  std::optional<Pipeline> pipeline;
  Detections dets;

  dds::DomainParticipant* participant = nullptr;
  dds::Publisher* publisher = nullptr;
  dds::Subscriber* subscriber = nullptr;
  dds::Topic* image_topic = nullptr;
  dds::Topic* det_topic = nullptr;
  dds::Topic* anom_topic = nullptr;
  dds::Topic* diag_topic = nullptr;
  dds::DataWriter* det_writer = nullptr;
  dds::DataWriter* anom_writer = nullptr;
  dds::DataWriter* diag_writer = nullptr;
  dds::DataReader* reader = nullptr;

  struct Slot {
    sensor_msgs::msg::dds_::Image_ img;
    PixelFormat format = PixelFormat::kRgb8;
    std::int64_t received_ns = 0;
  };
  Slot slots[3];
  std::atomic<std::uint32_t> latest{1};  // slot index | kFresh | kStop
  int write_idx = 0;                     // listener thread only
  int proc_idx = 2;                      // processing thread only

  // Processing thread -> publisher thread: a ring of finished frames (single producer, single
  // consumer). Fast DDS 2.9's reliable StatefulWriter allocates inside write() (std::function
  // in for_matched_readers, check_acked_status: 10 heap calls a write, measured), so the writes
  // run on their own thread and the processing thread stays allocation-free.
  struct Result {
    Detections dets;
    std::int32_t sec = 0;
    std::uint32_t nanosec = 0;
    char frame_id[kFrameIdMax + 1] = {};
    std::int64_t received_ns = 0;
  };
  static constexpr int kResults = 8;
  Result results[kResults];
  std::atomic<std::uint64_t> res_head{0}, res_tail{0};  // produced / consumed counts
  std::atomic<std::uint32_t> res_signal{0};             // bumped on every change, for wait()
  std::atomic<bool> pub_stop{false};
  std::atomic<bool> proc_stop{false};

  std::atomic<std::uint64_t> frames_in{0}, processed{0}, dropped{0}, publish_errors{0};
  std::array<std::atomic<std::uint64_t>, kFrameRejectReasons> rejected{};
  std::atomic<std::int64_t> last_frame_ns{0};
  std::array<std::atomic<float>, kRing> e2e_ms{}, mae_ms{};
  std::atomic<std::uint64_t> ring_n{0};
  std::atomic<std::uint8_t> health{static_cast<std::uint8_t>(HealthState::kStale)};
  // The latency budget (health.latency_budget_ms over health.latency_window frames): fed and
  // evaluated on the publisher thread, read by the diagnostics thread through the atomics.
  std::optional<LatencyBudgetMonitor> budget;
  std::atomic<bool> over_budget{false};
  std::atomic<float> window_p99_ms{0.0f};

  std::thread proc_thread, pub_thread, diag_thread;
  std::mutex diag_mu;
  std::condition_variable diag_cv;
  bool diag_stop = false;
  bool is_active = false;

  ~Impl() override {
    stop();
    if (participant != nullptr) {
      participant->delete_contained_entities();
      dds::DomainParticipantFactory::get_instance()->delete_participant(participant);
    }
  }

  // Fast DDS listener thread: take every sample into the write slot, check it, hand it over.
  void on_data_available(dds::DataReader* r) override {
    dds::SampleInfo info;
    Slot* s = &slots[write_idx];
    while (r->take_next_sample(&s->img, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      frames_in.fetch_add(1, std::memory_order_relaxed);
      const std::int64_t t = now_ns();
      last_frame_ns.store(t, std::memory_order_relaxed);
      PixelFormat f{};
      const FrameReject why = check_frame(
          s->img.width(), s->img.height(), s->img.encoding().c_str(), s->img.step(),
          s->img.data().size(), cfg.pipeline.max_frame_width, cfg.pipeline.max_frame_height, &f);
      if (why != FrameReject::kNone) {
        rejected[static_cast<std::size_t>(why)].fetch_add(1, std::memory_order_relaxed);
        continue;  // the slot is reused for the next sample
      }
      s->format = f;
      s->received_ns = t;
      const std::uint32_t prev = latest.exchange(static_cast<std::uint32_t>(write_idx) | kFresh,
                                                 std::memory_order_acq_rel);
      if (prev & kFresh) dropped.fetch_add(1, std::memory_order_relaxed);
      write_idx = static_cast<int>(prev & kIndexMask);
      latest.notify_one();
      s = &slots[write_idx];
    }
  }

  void process_loop() noexcept {
    pthread_setname_np(pthread_self(), "anomnovic-proc");
    if (!cfg.pipeline.cpus.empty()) runtime::pin_current_thread(cfg.pipeline.cpus[0]);
    for (;;) {
      std::uint32_t v = latest.load(std::memory_order_acquire);
      while (!(v & kFresh) && !(v & kStop) && !proc_stop.load(std::memory_order_acquire)) {
        latest.wait(v, std::memory_order_acquire);
        v = latest.load(std::memory_order_acquire);
      }
      // proc_stop as well as the kStop bit: a listener callback still running while the reader
      // is deleted could clear the bit with its exchange.
      if ((v & kStop) || proc_stop.load(std::memory_order_acquire)) return;
      const std::uint32_t prev =
          latest.exchange(static_cast<std::uint32_t>(proc_idx), std::memory_order_acq_rel);
      if (prev & kStop) return;
      proc_idx = static_cast<int>(prev & kIndexMask);
      Slot& s = slots[proc_idx];
      const FrameView f{static_cast<int>(s.img.width()), static_cast<int>(s.img.height()), s.format,
                        s.img.step(), s.img.data().data()};
      if (pipeline->process(f, dets) != ProcessStatus::kOk) {
        rejected[static_cast<std::size_t>(FrameReject::kTooLarge)].fetch_add(1);
        continue;
      }
      const std::int32_t sec = s.img.header().stamp().sec();
      const std::uint32_t nanosec = s.img.header().stamp().nanosec();
      const std::uint64_t h = res_head.load(std::memory_order_relaxed);
      if (h - res_tail.load(std::memory_order_acquire) >= static_cast<std::uint64_t>(kResults)) {
        publish_errors.fetch_add(1, std::memory_order_relaxed);  // writer thread behind: lost
      } else {
        Result& r = results[h % kResults];
        r.dets.frame_width = dets.frame_width;
        r.dets.frame_height = dets.frame_height;
        r.dets.count = dets.count;
        r.dets.times = dets.times;
        std::copy_n(dets.boxes.begin(), dets.count, r.dets.boxes.begin());
        r.dets.classified = dets.classified;
        std::copy_n(dets.classes.begin(), dets.classified, r.dets.classes.begin());
        r.sec = sec;
        r.nanosec = nanosec;
        const auto& fid = s.img.header().frame_id();
        const std::size_t n = std::min<std::size_t>(fid.size(), kFrameIdMax);
        std::memcpy(r.frame_id, fid.c_str(), n);
        r.frame_id[n] = '\0';
        r.received_ns = s.received_ns;
        res_head.store(h + 1, std::memory_order_release);
        res_signal.fetch_add(1, std::memory_order_release);
        res_signal.notify_one();
      }
      processed.fetch_add(1, std::memory_order_relaxed);
      if (observer.fn != nullptr) observer.fn(observer.ctx, dets, sec, nanosec);
    }
  }

  void publish_loop() noexcept {
    pthread_setname_np(pthread_self(), "anomnovic-pub");
    OutSample out;
    for (;;) {
      const std::uint32_t sig = res_signal.load(std::memory_order_acquire);
      const std::uint64_t t = res_tail.load(std::memory_order_relaxed);
      if (t == res_head.load(std::memory_order_acquire)) {
        if (pub_stop.load(std::memory_order_acquire)) return;
        res_signal.wait(sig, std::memory_order_acquire);
        continue;
      }
      const Result& r = results[t % kResults];
      out.sec = r.sec;
      out.nanosec = r.nanosec;
      out.frame_id = r.frame_id;
      out.dets = &r.dets;
      out.total_ms = static_cast<float>(now_ns() - r.received_ns) * 1e-6f;
      if (!det_writer->write(&out)) publish_errors.fetch_add(1, std::memory_order_relaxed);
      if (!anom_writer->write(&out)) publish_errors.fetch_add(1, std::memory_order_relaxed);
      const float e2e = static_cast<float>(now_ns() - r.received_ns) * 1e-6f;
      const std::uint64_t k = ring_n.load(std::memory_order_relaxed);
      e2e_ms[k % kRing].store(e2e, std::memory_order_relaxed);
      over_budget.store(budget->add(e2e), std::memory_order_relaxed);
      window_p99_ms.store(budget->window_p99_ms(), std::memory_order_relaxed);
      mae_ms[k % kRing].store(r.dets.times.mae_ms, std::memory_order_relaxed);
      ring_n.store(k + 1, std::memory_order_release);
      res_tail.store(t + 1, std::memory_order_release);
    }
  }

  NodeCounters counters() const noexcept {
    NodeCounters c;
    c.frames_in = frames_in.load();
    c.frames_processed = processed.load();
    c.frames_dropped = dropped.load();
    c.publish_errors = publish_errors.load();
    for (std::size_t i = 0; i < rejected.size(); ++i) c.rejected[i] = rejected[i].load();
    return c;
  }

  LatencySummary latency() const {
    const std::uint64_t n = std::min<std::uint64_t>(ring_n.load(std::memory_order_acquire), kRing);
    std::vector<float> e(n), m(n);
    for (std::uint64_t i = 0; i < n; ++i) {
      e[i] = e2e_ms[i].load(std::memory_order_relaxed);
      m[i] = mae_ms[i].load(std::memory_order_relaxed);
    }
    LatencySummary s;
    s.samples = static_cast<int>(n);
    s.p50_ms = percentile(e, 0.50);
    s.p99_ms = percentile(e, 0.99);
    s.mae_p50_ms = percentile(m, 0.50);
    return s;
  }

  void diagnostics_loop() {
    pthread_setname_np(pthread_self(), "anomnovic-diag");
    const auto period = std::chrono::duration<double>(cfg.diagnostics_period_s);
    NodeCounters prev = counters();
    diagnostic_msgs::msg::DiagnosticArray msg;
    for (;;) {
      {
        std::unique_lock<std::mutex> lock(diag_mu);
        if (diag_cv.wait_for(lock, period, [this] { return diag_stop; })) return;
      }
      const NodeCounters c = counters();
      const std::uint64_t got = c.frames_in - prev.frames_in;
      const std::uint64_t lost =
          (c.frames_dropped - prev.frames_dropped) + (c.rejected_total() - prev.rejected_total());
      prev = c;
      const std::int64_t last = last_frame_ns.load();
      HealthState h = HealthState::kOk;
      std::string why;  // what made it DEGRADED
      if (last == 0 || static_cast<double>(now_ns() - last) * 1e-9 > cfg.stale_after_s) {
        h = HealthState::kStale;
      } else {
        char buf[160];
        if (got > 0 &&
            static_cast<double>(lost) / static_cast<double>(got) > cfg.degraded_loss_fraction) {
          h = HealthState::kDegraded;
          std::snprintf(buf, sizeof(buf), "%llu of %llu frames dropped or rejected",
                        static_cast<unsigned long long>(lost),
                        static_cast<unsigned long long>(got));
          why = buf;
        }
        if (over_budget.load(std::memory_order_relaxed)) {
          h = HealthState::kDegraded;
          std::snprintf(buf, sizeof(buf),
                        "latency p99 %.3f ms > budget %g ms over the last %d frames",
                        static_cast<double>(window_p99_ms.load(std::memory_order_relaxed)),
                        cfg.latency_budget_ms, budget->window());
          why += (why.empty() ? "" : "; ") + std::string(buf);
        }
      }
      health.store(static_cast<std::uint8_t>(h));
      publish_diagnostics(msg, c, h, why);
    }
  }

  void publish_diagnostics(diagnostic_msgs::msg::DiagnosticArray& msg, const NodeCounters& c,
                           HealthState h, const std::string& why) {
    const auto wall = std::chrono::system_clock::now().time_since_epoch();
    const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(wall).count();
    msg.header().stamp().sec(static_cast<std::int32_t>(ns / 1000000000));
    msg.header().stamp().nanosec(static_cast<std::uint32_t>(ns % 1000000000));
    msg.header().frame_id("");
    diagnostic_msgs::msg::DiagnosticStatus st;
    st.level(h == HealthState::kOk ? 0 : (h == HealthState::kDegraded ? 1 : 3));
    st.name("anomnovic: detector");
    st.message(why.empty() ? std::string(to_string(h)) : std::string(to_string(h)) + ": " + why);
    st.hardware_id("");
    auto kv = [&st](const std::string& k, const std::string& v) {
      diagnostic_msgs::msg::KeyValue e;
      e.key(k);
      e.value(v);
      st.values().push_back(e);
    };
    kv("frames_in", std::to_string(c.frames_in));
    kv("frames_processed", std::to_string(c.frames_processed));
    kv("frames_dropped", std::to_string(c.frames_dropped));
    for (int r = 1; r < kFrameRejectReasons; ++r) {
      kv(std::string("rejected_") + to_string(static_cast<FrameReject>(r)),
         std::to_string(c.rejected[static_cast<std::size_t>(r)]));
    }
    kv("publish_errors", std::to_string(c.publish_errors));
    const LatencySummary l = latency();
    char buf[32];
    std::snprintf(buf, sizeof(buf), "%.3f", static_cast<double>(l.p50_ms));
    kv("latency_p50_ms", buf);
    std::snprintf(buf, sizeof(buf), "%.3f", static_cast<double>(l.p99_ms));
    kv("latency_p99_ms", buf);
    std::snprintf(buf, sizeof(buf), "%g", cfg.latency_budget_ms);
    kv("latency_budget_ms", buf);  // 0: off
    kv("latency_window", std::to_string(cfg.latency_window));
    std::snprintf(buf, sizeof(buf), "%.3f",
                  static_cast<double>(window_p99_ms.load(std::memory_order_relaxed)));
    kv("latency_window_p99_ms", buf);
    kv("over_budget", over_budget.load(std::memory_order_relaxed) ? "true" : "false");
    kv("state", to_string(h));
    msg.status().clear();
    msg.status().push_back(std::move(st));
    diag_writer->write(&msg);
  }

  void stop() noexcept {
    if (reader != nullptr) {
      reader->set_listener(nullptr);
      subscriber->delete_datareader(reader);
      reader = nullptr;
    }
    if (proc_thread.joinable()) {
      proc_stop.store(true, std::memory_order_release);
      latest.fetch_or(kStop);
      latest.notify_all();
      proc_thread.join();
    }
    if (pub_thread.joinable()) {
      pub_stop.store(true, std::memory_order_release);
      res_signal.fetch_add(1, std::memory_order_release);
      res_signal.notify_all();
      pub_thread.join();  // after publishing what the processing thread finished
    }
    if (diag_thread.joinable()) {
      {
        std::lock_guard<std::mutex> lock(diag_mu);
        diag_stop = true;
      }
      diag_cv.notify_all();
      diag_thread.join();
    }
    is_active = false;
  }
};

DetectorNode::DetectorNode(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
DetectorNode::~DetectorNode() = default;

runtime::Expected<std::unique_ptr<DetectorNode>> DetectorNode::configure(const NodeConfig& config,
                                                                         FrameObserver observer) {
  auto impl = std::make_unique<Impl>();
  impl->cfg = config;
  impl->observer = observer;
  NodeConfig& c = impl->cfg;
  if (c.qos_profiles_file.empty()) c.qos_profiles_file = default_qos_profiles_file();
  const std::array<qos::ProfileRef, 4> required = {{
      {c.participant_profile, qos::ProfileKind::kParticipantProfile},
      {c.camera_reader_profile, qos::ProfileKind::kDataReaderProfile},
      {c.detections_writer_profile, qos::ProfileKind::kDataWriterProfile},
      {c.diagnostics_writer_profile, qos::ProfileKind::kDataWriterProfile},
  }};
  if (std::string e = qos::load_profiles(c.qos_profiles_file, required); !e.empty()) {
    return runtime::make_error(Status::kInvalidArgument, e);
  }
  // The pipeline's configuring thread is not the processing thread: that one pins itself to
  // cpus[0] at activate(); check now that it can.
  c.pipeline.pin_caller = false;
  if (!c.pipeline.cpus.empty()) {
    bool pinned = false;
    std::thread([&] { pinned = runtime::pin_current_thread(c.pipeline.cpus[0]); }).join();
    if (!pinned) {
      return runtime::make_error(Status::kInvalidArgument,
                                 "pipeline.cpus: cannot pin the processing thread to CPU " +
                                     std::to_string(c.pipeline.cpus[0]));
    }
  }
  if (!(c.latency_budget_ms >= 0.0) || !(c.latency_budget_ms <= 3600e3)) {
    return runtime::make_error(Status::kInvalidArgument,
                               "health.latency_budget_ms: expected a number in [0, 3600000] (0: "
                               "off), got " +
                                   std::to_string(c.latency_budget_ms));
  }
  if (c.latency_window < 1 || c.latency_window > LatencyBudgetMonitor::kMaxWindow) {
    return runtime::make_error(Status::kInvalidArgument,
                               "health.latency_window: expected an integer in [1, " +
                                   std::to_string(LatencyBudgetMonitor::kMaxWindow) + "], got " +
                                   std::to_string(c.latency_window));
  }
  auto pipeline = Pipeline::configure(c.pipeline);
  if (!pipeline) return pipeline.error();
  impl->pipeline.emplace(std::move(*pipeline));
  impl->dets = impl->pipeline->make_detections();
  impl->budget.emplace(c.latency_budget_ms, c.latency_window);
  for (auto& r : impl->results) r.dets = impl->pipeline->make_detections();
  const std::size_t frame_bytes = std::min<std::size_t>(
      idl::kMaxImageBytes,
      static_cast<std::size_t>(c.pipeline.max_frame_width) * c.pipeline.max_frame_height * 3);
  for (auto& s : impl->slots) s.img.data().reserve(frame_bytes);

  auto topic_name = [&](const std::string& ros,
                        const char* field) -> runtime::Expected<std::string> {
    const auto n = idl::ros_topic_to_dds(ros);
    if (!n.ok()) {
      return runtime::make_error(Status::kInvalidArgument, std::string(field) + ": " + n.error);
    }
    return n.name;
  };
  auto image_name = topic_name(c.image_topic, "topics.image");
  auto det_name = topic_name(c.detections_topic, "topics.detections");
  auto anom_name = topic_name(c.anomaly_topic, "topics.anomaly_detections");
  auto diag_name = topic_name(c.diagnostics_topic, "topics.diagnostics");
  for (const auto* e : {&image_name, &det_name, &anom_name, &diag_name}) {
    if (!*e) return e->error();
  }

  auto* factory = dds::DomainParticipantFactory::get_instance();
  if (c.security.enabled()) {
    if (std::string e = check_security_config(c.security); !e.empty()) {
      return runtime::make_error(Status::kInvalidArgument, e);
    }
    // The participant profile's QoS plus the builtin security plugins; Fast DDS 2.9 takes only
    // absolute "file://" URIs.
    dds::DomainParticipantQos pq;
    if (factory->get_participant_qos_from_profile(c.participant_profile, pq) !=
        ReturnCode_t::RETCODE_OK) {
      return runtime::make_error(
          Status::kInvalidArgument,
          "qos.participant: no participant profile '" + c.participant_profile + "'");
    }
    auto uri = [](const std::string& f) {
      return "file://" + std::filesystem::absolute(f).lexically_normal().string();
    };
    const std::string& perm_ca =
        c.security.permissions_ca.empty() ? c.security.identity_ca : c.security.permissions_ca;
    const std::pair<const char*, std::string> props[] = {
        {"dds.sec.auth.plugin", "builtin.PKI-DH"},
        {"dds.sec.auth.builtin.PKI-DH.identity_ca", uri(c.security.identity_ca)},
        {"dds.sec.auth.builtin.PKI-DH.identity_certificate", uri(c.security.certificate)},
        {"dds.sec.auth.builtin.PKI-DH.private_key", uri(c.security.private_key)},
        {"dds.sec.access.plugin", "builtin.Access-Permissions"},
        {"dds.sec.access.builtin.Access-Permissions.permissions_ca", uri(perm_ca)},
        {"dds.sec.access.builtin.Access-Permissions.governance", uri(c.security.governance)},
        {"dds.sec.access.builtin.Access-Permissions.permissions", uri(c.security.permissions)},
        {"dds.sec.crypto.plugin", "builtin.AES-GCM-GMAC"},
    };
    auto& list = pq.properties().properties();
    for (const auto& [name, value] : props) {
      list.erase(
          std::remove_if(list.begin(), list.end(), [&](const auto& p) { return p.name() == name; }),
          list.end());
      list.emplace_back(name, value);
    }
    impl->participant = factory->create_participant(c.domain_id, pq);
  } else {
    impl->participant =
        factory->create_participant_with_profile(c.domain_id, c.participant_profile);
  }
  if (impl->participant == nullptr) {
    return runtime::make_error(
        Status::kInternal,
        "DDS: cannot create a participant on domain " + std::to_string(c.domain_id) +
            " with profile '" + c.participant_profile + "'" +
            (c.security.enabled() ? " and DDS Security (certificate '" + c.security.certificate +
                                        "': a wrong CA, key or unsigned document is refused)"
                                  : std::string()) +
            " (see the Fast DDS log above)");
  }
  dds::DomainParticipant* p = impl->participant;
  dds::TypeSupport image_type(new sensor_msgs::msg::dds_::Image_PubSubType());
  dds::TypeSupport det_type(new Detection2DArrayOutType(c.pipeline.max_detections));
  dds::TypeSupport anom_type(new AnomalyDetectionsOutType(c.pipeline.max_detections));
  dds::TypeSupport diag_type(new diagnostic_msgs::msg::DiagnosticArrayPubSubType());
  for (auto* t : {&image_type, &det_type, &anom_type, &diag_type}) {
    if (t->register_type(p) != ReturnCode_t::RETCODE_OK) {
      return runtime::make_error(Status::kInternal,
                                 "DDS: cannot register type " + t->get_type_name());
    }
  }
  impl->image_topic =
      p->create_topic(*image_name, image_type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  impl->det_topic = p->create_topic(*det_name, det_type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  impl->anom_topic = p->create_topic(*anom_name, anom_type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  impl->diag_topic = p->create_topic(*diag_name, diag_type.get_type_name(), dds::TOPIC_QOS_DEFAULT);
  if (!impl->image_topic || !impl->det_topic || !impl->anom_topic || !impl->diag_topic) {
    return runtime::make_error(Status::kInternal,
                               "DDS: cannot create the topics (two topics with one name?)");
  }
  impl->publisher = p->create_publisher(dds::PUBLISHER_QOS_DEFAULT);
  impl->subscriber = p->create_subscriber(dds::SUBSCRIBER_QOS_DEFAULT);
  if (!impl->publisher || !impl->subscriber) {
    return runtime::make_error(Status::kInternal, "DDS: cannot create publisher / subscriber");
  }
  impl->det_writer =
      impl->publisher->create_datawriter_with_profile(impl->det_topic, c.detections_writer_profile);
  impl->anom_writer = impl->publisher->create_datawriter_with_profile(impl->anom_topic,
                                                                      c.detections_writer_profile);
  impl->diag_writer = impl->publisher->create_datawriter_with_profile(impl->diag_topic,
                                                                      c.diagnostics_writer_profile);
  if (!impl->det_writer || !impl->anom_writer || !impl->diag_writer) {
    return runtime::make_error(Status::kInternal, "DDS: cannot create the writers with profiles '" +
                                                      c.detections_writer_profile + "' / '" +
                                                      c.diagnostics_writer_profile + "'");
  }
  return std::unique_ptr<DetectorNode>(new DetectorNode(std::move(impl)));
}

runtime::Result DetectorNode::activate() {
  Impl& m = *impl_;
  if (m.is_active) return {};
  m.latest.store(1);
  m.write_idx = 0;
  m.proc_idx = 2;
  m.diag_stop = false;
  m.last_frame_ns.store(0);
  m.pub_stop.store(false);
  m.proc_stop.store(false);
  m.res_head.store(0);
  m.res_tail.store(0);
  m.budget->reset();
  m.over_budget.store(false);
  m.window_p99_ms.store(0.0f);
  m.pub_thread = std::thread([&m] { m.publish_loop(); });
  m.proc_thread = std::thread([&m] { m.process_loop(); });
  m.diag_thread = std::thread([&m] { m.diagnostics_loop(); });
  m.reader = m.subscriber->create_datareader_with_profile(
      m.image_topic, m.cfg.camera_reader_profile, &m, dds::StatusMask::data_available());
  if (m.reader == nullptr) {
    m.stop();
    return runtime::make_error(Status::kInternal,
                               "DDS: cannot create the camera reader with "
                               "profile '" +
                                   m.cfg.camera_reader_profile + "'");
  }
  m.is_active = true;
  return {};
}

void DetectorNode::deactivate() noexcept { impl_->stop(); }
bool DetectorNode::active() const noexcept { return impl_->is_active; }
NodeCounters DetectorNode::counters() const noexcept { return impl_->counters(); }
LatencySummary DetectorNode::latency() const { return impl_->latency(); }
HealthState DetectorNode::health() const noexcept {
  return static_cast<HealthState>(impl_->health.load());
}
const Pipeline& DetectorNode::pipeline() const noexcept { return *impl_->pipeline; }
const NodeConfig& DetectorNode::config() const noexcept { return impl_->cfg; }

}  // namespace anomnovic::component
