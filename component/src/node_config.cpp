// node_config.cpp: YAML -> NodeConfig (see node_config.hpp), with yaml-cpp.
#include "anomnovic/component/node_config.hpp"

#include <yaml-cpp/yaml.h>

#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>

#include "anomnovic/component/latency_budget.hpp"
#include "anomnovic/component/localize_config.hpp"
#include "anomnovic/idl/ros_names.hpp"

namespace anomnovic::component {

using runtime::Status;

namespace {

namespace fs = std::filesystem;

std::string scalar_text(const YAML::Node& n) {
  if (n.IsScalar()) return "'" + n.Scalar() + "'";
  if (n.IsSequence()) return "a list";
  if (n.IsMap()) return "a map";
  return "nothing";
}

// Walks one YAML map; the first problem is kept in *error as "<origin>: <path.key>: ...".
class MapReader {
 public:
  MapReader(const YAML::Node& node, std::string prefix, const std::string& origin,
            std::string* error)
      : node_(node), prefix_(std::move(prefix)), origin_(origin), error_(error) {}

  bool present(const char* key) const { return node_[key].IsDefined() && !node_[key].IsNull(); }
  YAML::Node child(const char* key) {
    seen_.insert(key);
    return node_[key];
  }
  std::string path(const char* key) const { return prefix_.empty() ? key : prefix_ + "." + key; }

  void fail(const char* key, const std::string& what) {
    if (error_->empty()) *error_ = origin_ + ": " + path(key) + ": " + what;
  }

  template <class T>
  void get(const char* key, T* out, const char* expected) {
    seen_.insert(key);
    const YAML::Node n = node_[key];
    if (!n.IsDefined() || n.IsNull()) return;
    if (!n.IsScalar()) {
      fail(key, std::string("expected ") + expected + ", got " + scalar_text(n));
      return;
    }
    try {
      *out = n.as<T>();
    } catch (const YAML::Exception&) {
      fail(key, std::string("expected ") + expected + ", got " + scalar_text(n));
    }
  }
  void get_int(const char* key, int* out, int lo, int hi) {
    const int before = *out;
    const std::string expected =
        "an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]";
    get(key, out, expected.c_str());
    if (*out < lo || *out > hi) {
      fail(key, "expected " + expected + ", got " + std::to_string(*out));
      *out = before;
    }
  }
  void get_double(const char* key, double* out, double lo, double hi, bool open_lo) {
    get(key, out, "a number");
    if (!(open_lo ? *out > lo : *out >= lo) || !(*out <= hi)) {
      std::ostringstream s;
      s << "expected a number in " << (open_lo ? "(" : "[") << lo << ", " << hi << "], got "
        << *out;
      fail(key, s.str());
    }
  }
  void get_float(const char* key, float* out) { get(key, out, "a number"); }

  // Unknown keys are errors (a misspelt key must not silently fall back to a default).
  void finish() {
    if (!error_->empty()) return;
    for (const auto& kv : node_) {
      const std::string k = kv.first.as<std::string>();
      if (seen_.count(k) == 0) {
        *error_ = origin_ + ": " + path(k.c_str()) + ": unknown key";
        return;
      }
    }
  }

 private:
  YAML::Node node_;
  std::string prefix_;
  const std::string& origin_;
  std::string* error_;
  std::set<std::string> seen_;
};

bool sub_map(MapReader& parent, const char* key, YAML::Node* out) {
  YAML::Node n = parent.child(key);
  if (!n.IsDefined() || n.IsNull()) return false;
  if (!n.IsMap()) {
    parent.fail(key, "expected a map, got " + scalar_text(n));
    return false;
  }
  *out = n;
  return true;
}

std::string resolve(const std::string& p, const std::string& base_dir) {
  if (p.empty() || fs::path(p).is_absolute() || base_dir.empty()) return p;
  return (fs::path(base_dir) / p).lexically_normal().string();
}

}  // namespace

runtime::Expected<NodeConfig> parse_node_config(const std::string& yaml_text,
                                                const std::string& origin) {
  YAML::Node root;
  try {
    root = YAML::Load(yaml_text);
  } catch (const YAML::Exception& e) {
    return runtime::make_error(Status::kParseError, origin + ": not valid YAML: " + e.what());
  }
  if (!root.IsMap()) {
    return runtime::make_error(
        Status::kParseError, origin + ": expected a YAML map at the top, got " + scalar_text(root));
  }
  NodeConfig c;
  std::string err;
  const std::string base = fs::path(origin).parent_path().string();
  MapReader top(root, "", origin, &err);
  top.get_int("domain_id", &c.domain_id, 0, 232);

  YAML::Node n;
  if (sub_map(top, "topics", &n)) {
    MapReader r(n, "topics", origin, &err);
    const std::pair<const char*, std::string*> topics[] = {{"image", &c.image_topic},
                                                           {"detections", &c.detections_topic},
                                                           {"anomaly_detections", &c.anomaly_topic},
                                                           {"diagnostics", &c.diagnostics_topic}};
    for (const auto& [key, dst] : topics) {
      r.get(key, dst, "a ROS topic name");
      const auto dds = idl::ros_topic_to_dds(*dst);
      if (!dds.ok()) r.fail(key, dds.error);
    }
    r.finish();
  }
  if (sub_map(top, "qos", &n)) {
    MapReader r(n, "qos", origin, &err);
    r.get("profiles_file", &c.qos_profiles_file, "a file name");
    r.get("participant", &c.participant_profile, "a profile name");
    r.get("camera_reader", &c.camera_reader_profile, "a profile name");
    r.get("detections_writer", &c.detections_writer_profile, "a profile name");
    r.get("diagnostics_writer", &c.diagnostics_writer_profile, "a profile name");
    r.finish();
    c.qos_profiles_file = resolve(c.qos_profiles_file, base);
  }
  if (sub_map(top, "security", &n)) {
    MapReader r(n, "security", origin, &err);
    NodeConfig::Security& s = c.security;
    const std::pair<const char*, std::string*> files[] = {
        {"identity_ca", &s.identity_ca}, {"certificate", &s.certificate},
        {"private_key", &s.private_key}, {"permissions_ca", &s.permissions_ca},
        {"governance", &s.governance},   {"permissions", &s.permissions}};
    for (const auto& [key, dst] : files) {
      r.get(key, dst, "a file name");
      *dst = resolve(*dst, base);
    }
    r.finish();
    if (err.empty()) {
      if (std::string e = check_security_config(s); !e.empty()) {
        err = origin + ": " + e;
      } else if (!s.enabled()) {
        err = origin +
              ": security: expected the files identity_ca, certificate, private_key, "
              "governance, permissions, got an empty map";
      }
    }
  }
  bool have_model = false;
  if (sub_map(top, "model", &n)) {
    MapReader r(n, "model", origin, &err);
    r.get("mae", &c.pipeline.model_dir, "a model directory");
    std::string localize_file;
    r.get("localize", &localize_file, "a localization JSON file");
    have_model = !c.pipeline.model_dir.empty();
    r.finish();
    c.pipeline.model_dir = resolve(c.pipeline.model_dir, base);
    // The model's own tuned thresholds (<mae>/localize.json, or model.localize, e.g. the
    // model's localize-plain.json) are the base; `localize:` below overrides single fields.
    if (have_model && err.empty()) {
      auto lc = localize_file.empty() ? model_localize_config(c.pipeline.model_dir)
                                      : load_localize_config(resolve(localize_file, base));
      if (!lc) {
        err = origin + (localize_file.empty() ? ": model.mae: " : ": model.localize: ") +
              lc.error().message;
      } else {
        c.pipeline.localize = *lc;
      }
    }
  }
  if (!have_model && err.empty()) {
    err = origin + ": model.mae: missing (the MAE model directory is required)";
  }
  if (sub_map(top, "pipeline", &n)) {
    MapReader r(n, "pipeline", origin, &err);
    PipelineConfig& p = c.pipeline;
    r.get_int("max_detections", &p.max_detections, 1, 1024);
    r.get_int("max_frame_width", &p.max_frame_width, 1, 16384);
    r.get_int("max_frame_height", &p.max_frame_height, 1, 16384);
    r.get_int("threads", &p.threads, 1, 256);
    r.get("isa", &p.isa, "scalar, avx2 or avx512");
    std::string placement = runtime::to_string(p.placement);
    r.get("placement", &placement, "static or dynamic");
    if (!runtime::parse_placement(placement, &p.placement)) {
      r.fail("placement", "expected static or dynamic, got '" + placement + "'");
    }
    const YAML::Node cpus = r.child("cpus");
    if (cpus.IsDefined() && !cpus.IsNull()) {
      std::string text;
      if (cpus.IsScalar()) {
        text = cpus.Scalar();
      } else if (cpus.IsSequence()) {
        for (std::size_t i = 0; i < cpus.size(); ++i) {
          text += (i ? "," : "") + (cpus[i].IsScalar() ? cpus[i].Scalar() : std::string("?"));
        }
      }
      if (!runtime::parse_cpu_list(text, &p.cpus)) {
        r.fail("cpus",
               "expected a CPU list like \"0-1\", \"0,2\" or [0, 2], got " + scalar_text(cpus));
      } else if (static_cast<int>(p.cpus.size()) != p.threads) {
        r.fail("cpus", "expected one CPU per thread (" + std::to_string(p.threads) +
                           " threads), got " + std::to_string(p.cpus.size()));
      }
    }
    r.finish();
  }
  if (sub_map(top, "localize", &n)) {
    MapReader r(n, "localize", origin, &err);
    LocalizeConfig& l = c.pipeline.localize;
    r.get_int("table_filter_radius", &l.table_filter_radius, 0, 32);
    std::string border = l.table_filter_border == FilterBorder::kZero ? "zero" : "valid_mean";
    r.get("table_filter_border", &border, "valid_mean or zero");
    if (border == "valid_mean") {
      l.table_filter_border = FilterBorder::kValidMean;
    } else if (border == "zero") {
      l.table_filter_border = FilterBorder::kZero;
    } else {
      r.fail("table_filter_border", "expected valid_mean or zero, got '" + border + "'");
    }
    r.get_float("table_threshold", &l.table_threshold);
    r.get_float("anomaly_threshold", &l.anomaly_threshold);
    r.get_float("recon_scale", &l.recon_scale);
    r.get_float("recon_threshold", &l.recon_threshold);
    const YAML::Node w = r.child("recon_channel_weight");
    if (w.IsDefined() && !w.IsNull()) {
      bool ok = w.IsSequence() && w.size() == 3;
      for (std::size_t i = 0; ok && i < 3; ++i) {
        try {
          l.recon_channel_weight[i] = w[i].as<float>();
        } catch (const YAML::Exception&) {
          ok = false;
        }
      }
      if (!ok)
        r.fail("recon_channel_weight", "expected a list of 3 numbers, got " + scalar_text(w));
    }
    r.get("connectivity", &l.connectivity, "4 or 8");
    r.get("min_area", &l.min_area, "an integer");
    r.get("max_components", &l.max_components, "an integer");
    r.get_float("merge_iou", &l.merge_iou);
    r.get_float("multi_intersect_frac", &l.multi_intersect_frac);
    r.get("multi_intersect_count", &l.multi_intersect_count, "an integer");
    r.get_float("score_floor", &l.score_floor);
    r.get("use_mask_iou", &l.use_mask_iou, "true or false");
    r.get_float("min_score", &l.min_score);
    r.get_float("score_mix", &l.score_mix);
    r.get("split_depth", &l.split_depth, "an integer");
    r.get("split_rise", &l.split_rise, "an integer");
    r.get("mae_shifts", &l.mae_shifts, "an integer");
    r.get_float("mae_zoom", &l.mae_zoom);
    // Only on / off here: the weights come from the model's localize.json (a true without them
    // would give every box the score 0.5).
    const bool had_rescore = l.rescore;
    r.get("rescore", &l.rescore, "true or false");
    if (l.rescore && !had_rescore) {
      r.fail("rescore", "true needs the weights of a tuned localize.json (it has none)");
    }
    r.get_float("variant_iou", &l.variant_iou);
    r.get_float("variant_soft", &l.variant_soft);
    r.get_float("variant_support", &l.variant_support);
    r.get_float("variant_support_iou", &l.variant_support_iou);
    // Like rescore: only off here (variants come from the model's localize.json).
    bool variants = !l.variants.empty();
    const bool had_variants = variants;
    r.get("variants", &variants, "true or false");
    if (variants && !had_variants) {
      r.fail("variants", "true needs the variants of a tuned localize.json (it has none)");
    }
    // The variants' boxes are pooled by their learned scores: without it, no variants either.
    if (!variants || !l.rescore) l.variants.clear();
    r.finish();
    if (err.empty()) {
      // The localizer's own range checks (it names the field); any map size will do.
      auto loc = Localizer::configure(l, 16, 1);
      if (!loc) err = origin + ": localize: " + loc.error().message;
    }
  }
  if (sub_map(top, "classifier", &n)) {
    // The optional NOVIC crop classifier (docs/novic.md): nouns as class_id.
    MapReader r(n, "classifier", origin, &err);
    PipelineConfig& p = c.pipeline;
    ClassifierOptions& o = p.classifier;
    r.get("model", &p.classifier_dir, "a classifier model directory");
    if (p.classifier_dir.empty()) r.fail("model", "missing (the classifier model directory)");
    p.classifier_dir = resolve(p.classifier_dir, base);
    std::string classes;
    r.get("classes", &classes, "a class list file");
    r.get_int("beam", &o.beam, 1, 64);
    r.get_int("max_crops", &o.max_crops, 1, 256);
    std::string mode = "p";
    r.get("mode", &mode, "p, r or greedy");
    if (!parse_classifier_mode(mode, &o.mode)) {
      r.fail("mode", "expected p, r or greedy, got '" + mode + "'");
    }
    r.get_float("temperature", &o.temperature);
    r.finish();
    if (err.empty() && !classes.empty()) {
      auto list = load_class_list(resolve(classes, base));
      if (!list) {
        err = origin + ": classifier.classes: " + list.error().message;
      } else {
        o.classes = std::move(*list);
      }
    }
  }
  if (sub_map(top, "health", &n)) {
    MapReader r(n, "health", origin, &err);
    r.get_double("stale_after_s", &c.stale_after_s, 0.0, 3600.0, true);
    r.get_double("degraded_loss_fraction", &c.degraded_loss_fraction, 0.0, 1.0, false);
    r.get_double("diagnostics_period_s", &c.diagnostics_period_s, 0.01, 3600.0, false);
    r.get_double("latency_budget_ms", &c.latency_budget_ms, 0.0, 3600e3, false);
    r.get_int("latency_window", &c.latency_window, 1, LatencyBudgetMonitor::kMaxWindow);
    r.finish();
  }
  top.finish();
  if (!err.empty()) return runtime::make_error(Status::kInvalidArgument, err);
  return c;
}

std::string check_security_config(const NodeConfig::Security& s) {
  if (!s.enabled()) return "";
  const std::pair<const char*, const std::string*> files[] = {
      {"identity_ca", &s.identity_ca}, {"certificate", &s.certificate},
      {"private_key", &s.private_key}, {"permissions_ca", &s.permissions_ca},
      {"governance", &s.governance},   {"permissions", &s.permissions}};
  for (const auto& [key, file] : files) {
    const std::string field = std::string("security.") + key;
    if (file->empty()) {
      if (std::string(key) == "permissions_ca") continue;  // defaults to identity_ca
      return field +
             ": missing (security needs identity_ca, certificate, private_key, "
             "governance and permissions)";
    }
    std::error_code ec;
    if (!fs::is_regular_file(*file, ec)) {
      return field + ": expected a readable file, got '" + *file + "' (" +
             (fs::exists(*file, ec) ? "not a regular file" : "no such file") + ")";
    }
    std::ifstream in(*file, std::ios::binary);
    if (!in) return field + ": cannot open '" + *file + "'";
  }
  return "";
}

runtime::Expected<NodeConfig> load_node_config(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return runtime::make_error(Status::kIoError, path + ": cannot open the config file");
  std::ostringstream s;
  s << in.rdbuf();
  return parse_node_config(s.str(), path);
}

}  // namespace anomnovic::component
