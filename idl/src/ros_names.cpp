#include "anomnovic/idl/ros_names.hpp"

#include <vector>

namespace anomnovic::idl {
namespace {

bool is_lower(char c) { return c >= 'a' && c <= 'z'; }
bool is_upper(char c) { return c >= 'A' && c <= 'Z'; }
bool is_digit(char c) { return c >= '0' && c <= '9'; }

DdsName fail(std::string what, std::string_view name, std::string_view why) {
  DdsName out;
  out.error = std::move(what) + " '" + std::string(name) + "': " + std::string(why);
  return out;
}

std::vector<std::string_view> split(std::string_view s, char sep) {
  std::vector<std::string_view> parts;
  std::size_t start = 0;
  while (true) {
    const std::size_t pos = s.find(sep, start);
    if (pos == std::string_view::npos) {
      parts.push_back(s.substr(start));
      return parts;
    }
    parts.push_back(s.substr(start, pos - start));
    start = pos + 1;
  }
}

}  // namespace

DdsName ros_topic_to_dds(std::string_view ros_topic) {
  const std::string what = "ROS topic name";
  if (ros_topic.empty()) return fail(what, ros_topic, "empty");
  for (char c : ros_topic) {
    if (c == '~' || c == '{' || c == '}') {
      return fail(what, ros_topic, "'~' and '{}' substitutions are not supported");
    }
    if (!(is_lower(c) || is_upper(c) || is_digit(c) || c == '_' || c == '/')) {
      return fail(what, ros_topic, "only [A-Za-z0-9_/] are allowed");
    }
  }
  std::string_view rel = ros_topic;
  if (rel.front() == '/') rel.remove_prefix(1);
  if (rel.empty()) return fail(what, ros_topic, "no name after the root '/'");
  if (rel.back() == '/') return fail(what, ros_topic, "ends with '/'");
  for (std::string_view token : split(rel, '/')) {
    if (token.empty()) return fail(what, ros_topic, "contains '//'");
    if (is_digit(token.front())) {
      return fail(what, ros_topic, "a name token starts with a digit");
    }
  }
  DdsName out;
  out.name.reserve(kRosTopicPrefix.size() + rel.size());
  out.name.append(kRosTopicPrefix);
  out.name.append(rel);
  return out;
}

DdsName ros_type_to_dds(std::string_view ros_type) {
  const std::string what = "ROS message type";
  const std::vector<std::string_view> parts = split(ros_type, '/');
  std::string_view pkg, name;
  if (parts.size() == 3) {
    if (parts[1] != "msg") {
      return fail(what, ros_type, "only message types (<pkg>/msg/<Name>) are supported");
    }
    pkg = parts[0];
    name = parts[2];
  } else if (parts.size() == 2) {
    pkg = parts[0];
    name = parts[1];
  } else {
    return fail(what, ros_type, "expected <pkg>/msg/<Name> or <pkg>/<Name>");
  }
  if (pkg.empty() || !is_lower(pkg.front())) {
    return fail(what, ros_type, "package must start with a lower-case letter");
  }
  for (char c : pkg) {
    if (!(is_lower(c) || is_digit(c) || c == '_')) {
      return fail(what, ros_type, "package may only hold [a-z0-9_]");
    }
  }
  if (name.empty() || !is_upper(name.front())) {
    return fail(what, ros_type, "type name must start with an upper-case letter");
  }
  for (char c : name) {
    if (!(is_lower(c) || is_upper(c) || is_digit(c))) {
      return fail(what, ros_type, "type name may only hold [A-Za-z0-9]");
    }
  }
  DdsName out;
  out.name.append(pkg).append("::msg::dds_::").append(name).append("_");
  return out;
}

}  // namespace anomnovic::idl
