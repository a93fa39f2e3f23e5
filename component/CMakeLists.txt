# anomnovic::component: image I/O and preprocessing, the `anomnovic` CLI.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)

add_library(anomnovic_component STATIC
  src/image_io.cpp
  src/infer_mae.cpp
  src/infer_tower.cpp
  src/infer_decoder.cpp
  src/infer_classifier.cpp
  src/coco_eval.cpp
  src/eval_command.cpp
  src/localize.cpp
  src/localize_config.cpp
  src/mae_shifts.cpp
  src/crops.cpp
  src/classifier.cpp
  src/detect_command.cpp
  src/preprocess.cpp
  src/pipeline.cpp
  src/latency_budget.cpp
)
add_library(anomnovic::component ALIAS anomnovic_component)
target_include_directories(anomnovic_component PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:include>)
target_link_libraries(anomnovic_component PUBLIC anomnovic::runtime CLI11::CLI11
  PRIVATE ${OpenCV_LIBS} nlohmann_json::nlohmann_json)
target_include_directories(anomnovic_component SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
target_compile_options(anomnovic_component PRIVATE ${ANOMNOVIC_WARNINGS})

add_executable(anomnovic src/main.cpp)
target_link_libraries(anomnovic PRIVATE anomnovic::component)
target_compile_options(anomnovic PRIVATE ${ANOMNOVIC_WARNINGS})

# The DDS component and its CLI (run, play, echo, demo): Fast DDS types and QoS, yaml-cpp config.
if(ANOMNOVIC_WITH_DDS)
  find_package(yaml-cpp REQUIRED)
  find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio highgui)  # play --video, echo --window
  add_library(anomnovic_component_dds STATIC src/node_config.cpp src/dds_node.cpp
    src/dds_commands.cpp src/ros_qos.cpp)
  target_link_libraries(anomnovic_component_dds PUBLIC anomnovic::component anomnovic::idl
    anomnovic::qos PRIVATE yaml-cpp ${OpenCV_LIBS} nlohmann_json::nlohmann_json)
  target_include_directories(anomnovic_component_dds SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(anomnovic_component_dds PRIVATE
    ANOMNOVIC_DEFAULT_QOS_PROFILES_FILE="${PROJECT_SOURCE_DIR}/qos/profiles.xml")
  target_compile_options(anomnovic_component_dds PRIVATE ${ANOMNOVIC_WARNINGS})
  target_link_libraries(anomnovic PRIVATE anomnovic_component_dds)
  target_compile_definitions(anomnovic PRIVATE ANOMNOVIC_HAVE_DDS=1)
endif()
