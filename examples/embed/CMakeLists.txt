# Embeds the AnomNOVIC-RT frame pipeline (no DDS) in a program of its own, built against the
# installed package:
#   cmake --install build --prefix /opt/anomnovic
#   cmake -S examples/embed -B build-embed -DCMAKE_PREFIX_PATH=/opt/anomnovic
#   cmake --build build-embed && build-embed/anomnovic_embed MODEL_DIR IMAGE
cmake_minimum_required(VERSION 3.25)
project(anomnovic_embed_example LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(anomnovic 0.1 REQUIRED)

add_executable(anomnovic_embed main.cpp)
target_link_libraries(anomnovic_embed PRIVATE anomnovic::pipeline)
