#include "json_config.hpp"

#include <fstream>
#include <sstream>

namespace anomnovic::runtime::json_config {
namespace {

std::string type_name(const nlohmann::json& v) { return v.type_name(); }

}  // namespace

Expected<nlohmann::json> read_object(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return make_error(Status::kIoError, path + ": cannot open for reading");
  std::stringstream ss;
  ss << in.rdbuf();
  nlohmann::json root = nlohmann::json::parse(ss.str(), nullptr, /*allow_exceptions=*/false);
  if (root.is_discarded()) return make_error(Status::kParseError, path + ": not valid JSON");
  if (!root.is_object()) {
    return make_error(Status::kParseError,
                      path + ": expected a JSON object at the top level, got " + type_name(root));
  }
  return root;
}

void Reader::fail(const std::string& field, const std::string& message) {
  if (!ok_) return;
  ok_ = false;
  error_ = make_error(Status::kParseError, file_ + ": field '" + field + "': " + message);
}

const nlohmann::json* Reader::lookup(const std::string& field) {
  const nlohmann::json* node = &root_;
  std::size_t start = 0;
  while (start <= field.size()) {
    const std::size_t dot = field.find('.', start);
    const std::string key =
        field.substr(start, dot == std::string::npos ? std::string::npos : dot - start);
    if (!node->is_object()) {
      fail(field, "expected an object on the way, got " + type_name(*node));
      return nullptr;
    }
    auto it = node->find(key);
    if (it == node->end()) {
      fail(field, "missing");
      return nullptr;
    }
    node = &*it;
    if (dot == std::string::npos) break;
    start = dot + 1;
  }
  return node;
}

int Reader::get_int(const std::string& field, int min_value, int max_value) {
  const nlohmann::json* v = lookup(field);
  if (v == nullptr) return min_value;
  if (!v->is_number_integer()) {
    fail(field, "expected an integer, got " + v->dump());
    return min_value;
  }
  const long long x = v->get<long long>();
  if (x < min_value || x > max_value) {
    fail(field, "expected an integer in [" + std::to_string(min_value) + ", " +
                    std::to_string(max_value) + "], got " + std::to_string(x));
    return min_value;
  }
  return static_cast<int>(x);
}

double Reader::get_number(const std::string& field, double min_value, double max_value) {
  const nlohmann::json* v = lookup(field);
  if (v == nullptr) return min_value;
  if (!v->is_number()) {
    fail(field, "expected a number, got " + v->dump());
    return min_value;
  }
  const double x = v->get<double>();
  if (!(x >= min_value && x <= max_value)) {
    std::ostringstream os;
    os << "expected a number in [" << min_value << ", " << max_value << "], got " << x;
    fail(field, os.str());
    return min_value;
  }
  return x;
}

std::string Reader::get_string(const std::string& field) {
  const nlohmann::json* v = lookup(field);
  if (v == nullptr) return {};
  if (!v->is_string()) {
    fail(field, "expected a string, got " + v->dump());
    return {};
  }
  return v->get<std::string>();
}

std::vector<double> Reader::get_numbers(const std::string& field, std::size_t count) {
  std::vector<double> out(count, 0.0);
  const nlohmann::json* v = lookup(field);
  if (v == nullptr) return out;
  if (!v->is_array() || v->size() != count) {
    fail(field, "expected an array of " + std::to_string(count) + " numbers, got " + v->dump());
    return out;
  }
  for (std::size_t i = 0; i < count; ++i) {
    if (!(*v)[i].is_number()) {
      fail(field, "expected an array of numbers, got " + v->dump());
      return out;
    }
    out[i] = (*v)[i].get<double>();
  }
  return out;
}

void Reader::reject_unknown(const std::string& object_field,
                            const std::vector<std::string>& known) {
  const nlohmann::json* obj = object_field.empty() ? &root_ : lookup(object_field);
  if (obj == nullptr || !obj->is_object()) return;
  for (auto it = obj->begin(); it != obj->end(); ++it) {
    bool found = false;
    for (const std::string& k : known) found = found || k == it.key();
    if (!found) {
      const std::string path = object_field.empty() ? it.key() : object_field + "." + it.key();
      fail(path, "unknown field (not part of this model's config)");
      return;
    }
  }
}

}  // namespace anomnovic::runtime::json_config
