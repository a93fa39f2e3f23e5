# AnomNOVIC-RT: real-time, prompt-free open-vocabulary object recognition.
# Dependencies point one way: component -> runtime -> kernels; idl and qos are leaves.
cmake_minimum_required(VERSION 3.25)
project(anomnovic VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(ANOMNOVIC_BUILD_TESTS "Build the test suite" ON)
option(ANOMNOVIC_BUILD_BENCH "Build the benchmarks (anomnovic-bench)" ON)
option(ANOMNOVIC_WITH_TORCH "Use libtorch for reference tests and the bench baseline" ON)
option(ANOMNOVIC_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(ANOMNOVIC_FATAL_WARNINGS "Treat warnings as errors" OFF)
option(ANOMNOVIC_WITH_DDS "Build the DDS parts (fastddsgen-generated ROS 2 types, QoS, tests)" ON)

set(ANOMNOVIC_WARNINGS -Wall -Wextra -Wpedantic -Wshadow -Wno-unused-parameter)
if(ANOMNOVIC_FATAL_WARNINGS)
  list(APPEND ANOMNOVIC_WARNINGS -Werror)
endif()
if(ANOMNOVIC_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(Threads REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(CLI11 REQUIRED)

if(ANOMNOVIC_WITH_TORCH)
  find_package(Torch QUIET)
  if(NOT Torch_FOUND)
    message(STATUS "libtorch not found: reference tests and the libtorch baseline are off")
    set(ANOMNOVIC_WITH_TORCH OFF)
  endif()
endif()

if(ANOMNOVIC_WITH_DDS)
  find_program(ANOMNOVIC_FASTDDSGEN fastddsgen)
  find_package(fastcdr QUIET)
  find_package(fastrtps QUIET)
  if(NOT ANOMNOVIC_FASTDDSGEN OR NOT fastcdr_FOUND OR NOT fastrtps_FOUND)
    message(FATAL_ERROR "ANOMNOVIC_WITH_DDS=ON needs fastddsgen and Fast DDS (fastrtps, fastcdr): "
      "fastddsgen='${ANOMNOVIC_FASTDDSGEN}' fastrtps_FOUND=${fastrtps_FOUND} "
      "fastcdr_FOUND=${fastcdr_FOUND}. Install them (tools/install-deps.sh: libfastrtps-dev "
      "fastddsgen) or configure with -DANOMNOVIC_WITH_DDS=OFF.")
  endif()
endif()

add_subdirectory(kernels)
add_subdirectory(runtime)
add_subdirectory(component)
add_subdirectory(idl)
if(ANOMNOVIC_WITH_DDS)
  add_subdirectory(qos)
endif()
include(cmake/install.cmake)  # cmake --install: the embeddable pipeline as package anomnovic
add_subdirectory(training)  # anomnovic-train, and the libtorch MAE the tests and bench use
if(ANOMNOVIC_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(ANOMNOVIC_BUILD_BENCH)
  add_subdirectory(bench)
endif()
