# anomnovic::component: image I/O and preprocessing, the `anomnovic` CLI.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)

add_library(anomnovic_component STATIC
  src/image_io.cpp
  src/infer_mae.cpp
  src/infer_tower.cpp
  src/infer_decoder.cpp
  src/coco_eval.cpp
  src/eval_command.cpp
  src/localize.cpp
  src/crops.cpp
  src/detect_command.cpp
  src/preprocess.cpp
  src/pipeline.cpp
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
