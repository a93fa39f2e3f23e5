# anomnovic::runtime: arena, tensor views, safetensors weights, pinned worker pool, graph
# plan/run, and the model graphs (MAE first).
add_library(anomnovic_runtime STATIC
  src/status.cpp
  src/safetensors.cpp
  src/npy.cpp
  src/arena.cpp
  src/worker_pool.cpp
  src/graph.cpp
  src/json_config.cpp
  src/bpe_tokenizer.cpp
  models/mae.cpp
  models/novic_decoder.cpp
  models/clip_tower.cpp
)
add_library(anomnovic::runtime ALIAS anomnovic_runtime)
target_include_directories(anomnovic_runtime PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:include>)
target_link_libraries(anomnovic_runtime PUBLIC anomnovic::kernels Threads::Threads
  PRIVATE nlohmann_json::nlohmann_json)
target_compile_options(anomnovic_runtime PRIVATE ${ANOMNOVIC_WARNINGS})
set_target_properties(anomnovic_runtime PROPERTIES POSITION_INDEPENDENT_CODE ON)
# bpe_tokenizer.cpp: zlib (gzip'd merges file) and ICU (NFC, lowercase, letter/number classes).
find_package(ZLIB REQUIRED)
find_package(ICU REQUIRED COMPONENTS uc)
target_link_libraries(anomnovic_runtime PRIVATE ZLIB::ZLIB ICU::uc)
