# ROS 2 package for the AnomNOVIC-RT messages, for ROS 2 users (colcon build in a ROS 2
# workspace: copy or symlink this folder into <ws>/src). Not part of the AnomNOVIC-RT CMake
# build, which uses ../../anomnovic_msgs/msg/*.idl (same fields, same wire layout).
cmake_minimum_required(VERSION 3.8)
project(anomnovic_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(vision_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AnomalyDetection.msg"
  "msg/AnomalyDetections.msg"
  DEPENDENCIES std_msgs vision_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
