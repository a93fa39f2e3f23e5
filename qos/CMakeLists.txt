# anomnovic::qos: Fast DDS XML QoS profiles (profiles.xml) and their loader.
add_library(anomnovic_qos STATIC src/qos.cpp)
add_library(anomnovic::qos ALIAS anomnovic_qos)
target_include_directories(anomnovic_qos PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:include>)
target_link_libraries(anomnovic_qos PUBLIC fastrtps fastcdr)
target_compile_options(anomnovic_qos PRIVATE ${ANOMNOVIC_WARNINGS})
# Where the profiles live in the source tree (tests and a development run use it).
set(ANOMNOVIC_QOS_PROFILES_FILE ${CMAKE_CURRENT_SOURCE_DIR}/profiles.xml
    CACHE INTERNAL "Fast DDS XML profiles of the component")
