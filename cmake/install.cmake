# `cmake --install`: the libraries and public headers for embedding the frame Pipeline without
# DDS (kernels, runtime, the component's non-DDS part; docs/component.md "Embedding") and the
# CMake package `anomnovic`:
#   find_package(anomnovic 0.1 REQUIRED)
#   target_link_libraries(app PRIVATE anomnovic::pipeline)
# Targets: anomnovic::kernels, anomnovic::runtime, anomnovic::component, anomnovic::pipeline
# (= component with everything below it). Everything is in the install component
# `anomnovic_dev` (`cmake --install BUILD --component anomnovic_dev`).
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
set(ANOMNOVIC_INSTALL_CMAKEDIR ${CMAKE_INSTALL_LIBDIR}/cmake/anomnovic)

add_library(anomnovic_pipeline INTERFACE)
add_library(anomnovic::pipeline ALIAS anomnovic_pipeline)
target_link_libraries(anomnovic_pipeline INTERFACE anomnovic_component)
set_target_properties(anomnovic_kernels PROPERTIES EXPORT_NAME kernels)
set_target_properties(anomnovic_runtime PROPERTIES EXPORT_NAME runtime)
set_target_properties(anomnovic_component PROPERTIES EXPORT_NAME component)
set_target_properties(anomnovic_pipeline PROPERTIES EXPORT_NAME pipeline)

install(TARGETS anomnovic_kernels anomnovic_runtime anomnovic_component anomnovic_pipeline
  EXPORT anomnovicTargets
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT anomnovic_dev
  INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
# The SentencePiece module runtime::SpmTokenizer dlopens (SigLIP class lists).
install(TARGETS anomnovic_spm LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}/anomnovic
  COMPONENT anomnovic_dev)
install(DIRECTORY ${PROJECT_SOURCE_DIR}/kernels/include/ ${PROJECT_SOURCE_DIR}/runtime/include/
  DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} COMPONENT anomnovic_dev)
# The DDS node's headers need Fast DDS and the generated types: not part of this package.
install(DIRECTORY ${PROJECT_SOURCE_DIR}/component/include/
  DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} COMPONENT anomnovic_dev
  PATTERN dds_node.hpp EXCLUDE PATTERN dds_commands.hpp EXCLUDE
  PATTERN node_config.hpp EXCLUDE PATTERN ros_qos.hpp EXCLUDE)
install(EXPORT anomnovicTargets NAMESPACE anomnovic::
  DESTINATION ${ANOMNOVIC_INSTALL_CMAKEDIR} COMPONENT anomnovic_dev)
configure_package_config_file(${CMAKE_CURRENT_LIST_DIR}/anomnovicConfig.cmake.in
  ${PROJECT_BINARY_DIR}/anomnovicConfig.cmake INSTALL_DESTINATION ${ANOMNOVIC_INSTALL_CMAKEDIR})
write_basic_package_version_file(${PROJECT_BINARY_DIR}/anomnovicConfigVersion.cmake
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/anomnovicConfig.cmake
  ${PROJECT_BINARY_DIR}/anomnovicConfigVersion.cmake
  DESTINATION ${ANOMNOVIC_INSTALL_CMAKEDIR} COMPONENT anomnovic_dev)
