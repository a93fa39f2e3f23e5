// object_pool.cpp: see object_pool.hpp.
#include "anomnovic/training/object_pool.hpp"

#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <set>

namespace anomnovic::training {

using runtime::Expected;
using runtime::Status;

namespace {
runtime::Error Error(std::string msg, Status code = Status::kInvalidArgument) {
  return runtime::make_error(code, std::move(msg));
}
}  // namespace

cv::Mat crop_to_alpha(const cv::Mat& rgba) {
  CV_Assert(rgba.type() == CV_8UC4);
  cv::Mat alpha;
  cv::extractChannel(rgba, alpha, 3);
  const cv::Rect box = cv::boundingRect(alpha);  // of the nonzero pixels
  if (box.empty()) return {};
  return rgba(box);
}

Expected<std::vector<Sprite>> load_object_pool(const std::string& data_dir,
                                               const std::string& split) {
  static const std::set<std::string> kSplits = {"train", "test", "distractor"};
  if (!split.empty() && !kSplits.count(split)) {
    return Error("object pool: unknown split '" + split + "' (expected train, test or distractor)");
  }
  const std::string dir = data_dir + "/objects";
  const std::string index = dir + "/objects.json";
  std::ifstream in(index);
  if (!in) {
    return Error(index + ": cannot open (run tools/fetch_data.sh to fetch the object pool)");
  }
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const std::exception& e) {
    return Error(index + ": not valid JSON: " + e.what());
  }
  if (!j.is_object() || !j.contains("objects") || !j["objects"].is_array()) {
    return Error(index + ": expected an object with an \"objects\" array");
  }
  std::vector<Sprite> out;
  std::set<std::string> ids;
  const auto& arr = j["objects"];
  for (std::size_t i = 0; i < arr.size(); ++i) {
    const auto& o = arr[i];
    const std::string where = index + ": objects[" + std::to_string(i) + "]";
    Sprite s;
    for (auto [key, dst] : {std::pair<const char*, std::string*>{"id", &s.id},
                            {"name", &s.name},
                            {"source", &s.source},
                            {"license", &s.license},
                            {"split", &s.split}}) {
      if (!o.is_object() || !o.contains(key) || !o[key].is_string() ||
          o[key].get<std::string>().empty()) {
        return Error(where + ": missing or empty string field \"" + key + "\"");
      }
      *dst = o[key].get<std::string>();
    }
    if (!o.contains("file") || !o["file"].is_string()) {
      return Error(where + ": missing string field \"file\"");
    }
    if (!kSplits.count(s.split)) {
      return Error(where + ": unknown split '" + s.split + "'");
    }
    if (!ids.insert(s.id).second) return Error(where + ": duplicate id '" + s.id + "'");
    if (!split.empty() && s.split != split) continue;
    const std::string file = dir + "/" + o["file"].get<std::string>();
    cv::Mat m = cv::imread(file, cv::IMREAD_UNCHANGED);
    if (m.empty()) return Error(file + ": cannot read image (" + where + ")");
    if (m.depth() != CV_8U || m.channels() != 4) {
      return Error(file + ": expected 8-bit RGBA, got " + std::to_string(m.channels()) +
                   " channels of depth " + std::to_string(m.depth()));
    }
    cv::cvtColor(m, m, cv::COLOR_BGRA2RGBA);
    cv::Mat cropped = crop_to_alpha(m);
    if (cropped.empty()) return Error(file + ": alpha channel is zero everywhere");
    s.rgba = cropped.clone();
    out.push_back(std::move(s));
  }
  if (out.empty()) {
    return Error(index + ": no objects in split '" + (split.empty() ? "*" : split) + "'");
  }
  return out;
}

}  // namespace anomnovic::training
