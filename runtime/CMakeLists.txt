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
  src/spm_tokenizer.cpp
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
# spm_tokenizer.cpp loads libanomnovic_spm.so (spm_module.cpp, the only code linking Debian's
# libsentencepiece-dev) with dlopen: libsentencepiece's private protobuf copy must not meet the
# libprotobuf that libtorch brings into the training, bench and reference-test processes.
include(GNUInstallDirs)
set(ANOMNOVIC_SPM_MODULE_DIR ${CMAKE_INSTALL_LIBDIR}/anomnovic)
target_link_libraries(anomnovic_runtime PRIVATE ${CMAKE_DL_LIBS})
target_compile_definitions(anomnovic_runtime PRIVATE
  ANOMNOVIC_SPM_MODULE_RELPATH="${ANOMNOVIC_SPM_MODULE_DIR}/libanomnovic_spm.so")
find_package(PkgConfig REQUIRED)
pkg_check_modules(SentencePiece REQUIRED IMPORTED_TARGET sentencepiece)
add_library(anomnovic_spm MODULE src/spm_module.cpp)
target_link_libraries(anomnovic_spm PRIVATE PkgConfig::SentencePiece)
target_compile_options(anomnovic_spm PRIVATE ${ANOMNOVIC_WARNINGS} -fvisibility=hidden)
# Build tree mirrors the install tree: bin/ and LIBDIR/anomnovic/.
set_target_properties(anomnovic_spm PROPERTIES
  LIBRARY_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/${ANOMNOVIC_SPM_MODULE_DIR})
add_dependencies(anomnovic_runtime anomnovic_spm)
