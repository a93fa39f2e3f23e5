#pragma once
// ROS 2 -> DDS name mapping: the one place that turns a ROS topic or message type name into the
// names ROS 2's rmw layers (rmw_fastrtps, rmw_cyclonedds) put on DDS (see shared docs dds.md §1):
//   topic "/camera/image_raw"      -> "rt/camera/image_raw"
//   type  "sensor_msgs/msg/Image"  -> "sensor_msgs::msg::dds_::Image_"
// Pure string functions, no Fast DDS dependency; call them at configure time (they allocate).

#include <cstddef>
#include <string>
#include <string_view>

namespace anomnovic::idl {

// Largest sensor_msgs/Image data (bytes) the bounded camera-reader type accepts; equals the
// sequence bound in idl/local/BoundedImage.idl (8 MiB: 1920x1080 rgb8 = 6.2 MB fits).
inline constexpr std::size_t kMaxImageBytes = 8u * 1024u * 1024u;

// DDS topic name prefix of ROS 2 message topics.
inline constexpr std::string_view kRosTopicPrefix = "rt/";

// A name, or the reason there is none (then `name` is empty).
struct DdsName {
  std::string name;
  std::string error;
  [[nodiscard]] bool ok() const { return error.empty(); }
};

// ROS topic name -> DDS topic name. Accepts a fully-qualified name ("/a/b") or a relative one
// ("a/b", taken relative to the root namespace, since the component has no node namespace).
// Rejects: empty, "/" alone, a trailing "/", "//", characters other than [A-Za-z0-9_/], a token
// starting with a digit, and "~"/"{}" substitutions (not expanded here). Error names the topic.
[[nodiscard]] DdsName ros_topic_to_dds(std::string_view ros_topic);

// ROS message type name -> DDS type name. Accepts "pkg/msg/Name" and the short "pkg/Name"
// (taken as a message). Package: lower-case letters, digits, '_', starting with a letter;
// Name: starts upper-case, then letters and digits. Services and actions are not supported.
[[nodiscard]] DdsName ros_type_to_dds(std::string_view ros_type);

}  // namespace anomnovic::idl
