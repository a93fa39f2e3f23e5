#include <gtest/gtest.h>

#include "anomnovic/idl/ros_names.hpp"

namespace {

using anomnovic::idl::ros_topic_to_dds;
using anomnovic::idl::ros_type_to_dds;

TEST(RosNames, TopicGetsRtPrefixWithoutLeadingSlash) {
  EXPECT_EQ(ros_topic_to_dds("/camera/image_raw").name, "rt/camera/image_raw");
  EXPECT_EQ(ros_topic_to_dds("camera/image_raw").name, "rt/camera/image_raw");
  EXPECT_EQ(ros_topic_to_dds("/anomnovic/detections").name, "rt/anomnovic/detections");
  EXPECT_EQ(ros_topic_to_dds("/diagnostics").name, "rt/diagnostics");
  EXPECT_TRUE(ros_topic_to_dds("/a_1/B2").ok());
}

TEST(RosNames, BadTopicsAreRejectedWithTheName) {
  for (const char* bad : {"", "/", "/camera/", "/camera//image", "/1camera", "~/image",
                          "/{node}/image", "/camera image", "/camera-image"}) {
    const auto r = ros_topic_to_dds(bad);
    EXPECT_FALSE(r.ok()) << "'" << bad << "'";
    EXPECT_TRUE(r.name.empty()) << bad;
    const std::string quoted = std::string("'").append(bad).append("'");
    EXPECT_NE(r.error.find(quoted), std::string::npos) << r.error;
  }
}

TEST(RosNames, TypeBecomesDdsUnderscoreName) {
  EXPECT_EQ(ros_type_to_dds("sensor_msgs/msg/Image").name, "sensor_msgs::msg::dds_::Image_");
  EXPECT_EQ(ros_type_to_dds("sensor_msgs/Image").name, "sensor_msgs::msg::dds_::Image_");
  EXPECT_EQ(ros_type_to_dds("vision_msgs/msg/Detection2DArray").name,
            "vision_msgs::msg::dds_::Detection2DArray_");
  EXPECT_EQ(ros_type_to_dds("anomnovic_msgs/msg/AnomalyDetections").name,
            "anomnovic_msgs::msg::dds_::AnomalyDetections_");
}

TEST(RosNames, BadTypesAreRejected) {
  for (const char* bad :
       {"", "Image", "sensor_msgs/srv/Image", "sensor_msgs/msg/image", "Sensor_msgs/msg/Image",
        "sensor_msgs/msg/Im_age", "a/b/c/D", "sensor_msgs//Image", "/msg/Image"}) {
    const auto r = ros_type_to_dds(bad);
    EXPECT_FALSE(r.ok()) << "'" << bad << "'";
    const std::string quoted = std::string("'").append(bad).append("'");
    EXPECT_NE(r.error.find(quoted), std::string::npos) << r.error;
  }
}

}  // namespace
