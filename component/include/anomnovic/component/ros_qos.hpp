// ros_qos.hpp: the QoS a stock ROS 2 node (rmw_fastrtps, Humble/Jazzy) gives its endpoints, for
// our peers that stand in for ROS nodes (`anomnovic play`, `echo`, `demo`, the DDS tests).
// Set explicitly: Fast DDS's own defaults differ (dds.md §1.5, P10).
#pragma once

#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/subscriber/qos/DataReaderQos.hpp>

namespace anomnovic::component {

// rclcpp SensorDataQoS: BEST_EFFORT, VOLATILE, KEEP_LAST 5; PREALLOCATED_WITH_REALLOC and no
// data sharing, as rmw_fastrtps sets up its publishers.
eprosima::fastdds::dds::DataWriterQos ros_sensor_data_writer_qos(
    const eprosima::fastdds::dds::Publisher& publisher);
// rclcpp QoS(depth): RELIABLE, VOLATILE, KEEP_LAST depth (ROS default: 10).
eprosima::fastdds::dds::DataReaderQos ros_default_reader_qos(
    const eprosima::fastdds::dds::Subscriber& subscriber, int depth = 10);

}  // namespace anomnovic::component
