# Tests: gtest executables registered with ctest, labelled by kind.
find_package(GTest REQUIRED)
include(GoogleTest)

# Heap-call counter (malloc/free interposer) for the no-allocation tests.
add_library(anomnovic_alloc_counter STATIC support/alloc_counter.cpp)
target_include_directories(anomnovic_alloc_counter PUBLIC support)

function(anomnovic_add_test name label)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE anomnovic::runtime GTest::gtest GTest::gtest_main)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/support
                                             ${PROJECT_SOURCE_DIR}/kernels/src)
  target_compile_options(${name} PRIVATE ${ANOMNOVIC_WARNINGS})
  gtest_discover_tests(${name} PROPERTIES LABELS ${label} TIMEOUT 600 DISCOVERY_TIMEOUT 60)
endfunction()

anomnovic_add_test(test_kernels kernel
  kernels/test_gemm.cpp
  kernels/test_gemm_packed_a.cpp
  kernels/test_ops.cpp
  kernels/test_attention.cpp
)
anomnovic_add_test(test_runtime unit
  unit/test_safetensors.cpp
  unit/test_npy.cpp
  unit/test_arena.cpp
  unit/test_worker_pool.cpp
  unit/test_cpu_features.cpp
)
target_link_libraries(test_runtime PRIVATE anomnovic_alloc_counter)
anomnovic_add_test(test_mae unit
  unit/test_mae_graph.cpp
)
target_link_libraries(test_mae PRIVATE anomnovic_alloc_counter)
anomnovic_add_test(test_bpe_tokenizer golden unit/test_bpe_tokenizer.cpp)
find_package(ZLIB REQUIRED)
target_link_libraries(test_bpe_tokenizer PRIVATE nlohmann_json::nlohmann_json ZLIB::ZLIB)
target_compile_definitions(test_bpe_tokenizer PRIVATE
  ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures")
anomnovic_add_test(test_coco_eval unit
  unit/test_coco_eval.cpp
)
target_link_libraries(test_coco_eval PRIVATE anomnovic::component nlohmann_json::nlohmann_json)
target_compile_definitions(test_coco_eval PRIVATE ANOMNOVIC_EXE="$<TARGET_FILE:anomnovic>")
add_dependencies(test_coco_eval anomnovic)
anomnovic_add_test(test_novic_decoder golden golden/test_novic_decoder.cpp
  golden/novic_golden.cpp)
target_link_libraries(test_novic_decoder PRIVATE anomnovic_alloc_counter nlohmann_json::nlohmann_json)
target_compile_definitions(test_novic_decoder PRIVATE
  ANOMNOVIC_NOVIC_FIXTURE_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/novic-decoder")
anomnovic_add_test(test_clip_tower golden golden/test_clip_tower.cpp
  golden/test_clip_tower_cli.cpp)
target_link_libraries(test_clip_tower PRIVATE anomnovic_alloc_counter anomnovic::component
  nlohmann_json::nlohmann_json)
target_compile_definitions(test_clip_tower PRIVATE
  ANOMNOVIC_CLIP_VIT_FIXTURE_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/clip-vit"
  ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
add_dependencies(test_clip_tower anomnovic)

find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
anomnovic_add_test(test_cli unit unit/test_cli_infer.cpp)
target_link_libraries(test_cli PRIVATE anomnovic::component ${OpenCV_LIBS})
target_include_directories(test_cli SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
target_compile_definitions(test_cli PRIVATE ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
add_dependencies(test_cli anomnovic)
anomnovic_add_test(test_localize unit unit/test_localize.cpp unit/test_localize_config.cpp)
target_link_libraries(test_localize PRIVATE anomnovic::component anomnovic_alloc_counter)
target_compile_definitions(test_localize PRIVATE
  ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures")
anomnovic_add_test(test_detect unit unit/test_detect.cpp)
target_link_libraries(test_detect PRIVATE anomnovic::component ${OpenCV_LIBS}
  nlohmann_json::nlohmann_json)
target_include_directories(test_detect SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
target_compile_definitions(test_detect PRIVATE ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>"
  ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures")
add_dependencies(test_detect anomnovic)
anomnovic_add_test(test_pipeline unit unit/test_pipeline.cpp)
target_link_libraries(test_pipeline PRIVATE anomnovic::component anomnovic_alloc_counter
  ${OpenCV_LIBS})
target_include_directories(test_pipeline SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
# The component's latency budget (windowed p99) on synthetic samples.
anomnovic_add_test(test_latency_budget unit unit/test_latency_budget.cpp)
target_link_libraries(test_latency_budget PRIVATE anomnovic::component anomnovic_alloc_counter)
# bench dds's fixed-bucket latency histogram (bench/histogram.cpp; no bench build needed).
anomnovic_add_test(test_bench_histogram unit unit/test_bench_histogram.cpp
  ${PROJECT_SOURCE_DIR}/bench/histogram.cpp)
target_include_directories(test_bench_histogram PRIVATE ${PROJECT_SOURCE_DIR}/bench)
target_link_libraries(test_bench_histogram PRIVATE nlohmann_json::nlohmann_json)
# cmake --install + find_package(anomnovic): examples/embed built against a temporary prefix.
anomnovic_add_test(test_install unit unit/test_install.cpp)
target_link_libraries(test_install PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_install PRIVATE ANOMNOVIC_CMAKE_COMMAND="${CMAKE_COMMAND}"
  ANOMNOVIC_BUILD_DIR="${PROJECT_BINARY_DIR}" ANOMNOVIC_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  ANOMNOVIC_EXAMPLE_DIR="${PROJECT_SOURCE_DIR}/examples/embed"
  ANOMNOVIC_CMAKE_GENERATOR="${CMAKE_GENERATOR}" ANOMNOVIC_CXX_COMPILER="${CMAKE_CXX_COMPILER}"
  ANOMNOVIC_VERSION="${PROJECT_VERSION}" ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>"
  ANOMNOVIC_EXAMPLE_FLAGS="$<$<BOOL:${ANOMNOVIC_SANITIZE}>:-fsanitize=address,undefined>")
add_dependencies(test_install anomnovic)  # builds the installed libraries too
anomnovic_add_test(test_infer_decoder golden unit/test_infer_decoder.cpp)
target_link_libraries(test_infer_decoder PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_infer_decoder PRIVATE
  ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures"
  ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
add_dependencies(test_infer_decoder anomnovic)
# Classifier plumbing (crops -> tower batch -> decoder beams) on a tiny classifier directory.
anomnovic_add_test(test_classifier unit unit/test_classifier.cpp)
target_link_libraries(test_classifier PRIVATE anomnovic::component anomnovic_alloc_counter
  nlohmann_json::nlohmann_json)
target_compile_definitions(test_classifier PRIVATE
  ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures"
  ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
add_dependencies(test_classifier anomnovic)
anomnovic_add_test(test_object_pool data unit/test_object_pool.cpp)
target_link_libraries(test_object_pool PRIVATE anomnovic_workspace nlohmann_json::nlohmann_json)
target_compile_definitions(test_object_pool PRIVATE
  ANOMNOVIC_DATA_DIR="${PROJECT_SOURCE_DIR}/data")  # written by tools/fetch_data.sh

# tools/convert_{mae,novic}_checkpoint.py need a python3 that imports torch (Debian
# python3-torch); the one on PATH may be another interpreter (e.g. pyenv), so the system one is
# tried too.
set(ANOMNOVIC_TORCH_PYTHON "")
find_program(ANOMNOVIC_PATH_PYTHON3 python3)
foreach(py ${ANOMNOVIC_PATH_PYTHON3} /usr/bin/python3)
  if(NOT ANOMNOVIC_TORCH_PYTHON AND EXISTS "${py}")
    execute_process(COMMAND "${py}" -c "import torch, numpy" RESULT_VARIABLE py_rc
      OUTPUT_QUIET ERROR_QUIET)
    if(py_rc EQUAL 0)
      set(ANOMNOVIC_TORCH_PYTHON "${py}")
    endif()
  endif()
endforeach()
# tools/convert_novic_checkpoint.py on the fixture's NOVIC checkpoint (skips without such python).
anomnovic_add_test(test_novic_convert golden golden/test_novic_convert.cpp golden/novic_golden.cpp)
target_link_libraries(test_novic_convert PRIVATE nlohmann_json::nlohmann_json anomnovic::component)
target_compile_definitions(test_novic_convert PRIVATE
  ANOMNOVIC_TORCH_PYTHON="${ANOMNOVIC_TORCH_PYTHON}"
  ANOMNOVIC_CONVERTER_PATH="${PROJECT_SOURCE_DIR}/tools/convert_novic_checkpoint.py"
  ANOMNOVIC_NOVIC_FIXTURE_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/novic-decoder"
  ANOMNOVIC_CLIP_BPE_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/clip-bpe")

# tools/safetensors_to_f16.py (shipped model directories stored as F16).
# tools/box_breakdown.py: hit / merged / fragment / missed objects and match / partial / spurious
# detections (python3 standard library only).
anomnovic_add_test(test_box_breakdown unit unit/test_box_breakdown.cpp)
target_link_libraries(test_box_breakdown PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_box_breakdown PRIVATE
  ANOMNOVIC_BREAKDOWN_TOOL="${PROJECT_SOURCE_DIR}/tools/box_breakdown.py")
anomnovic_add_test(test_safetensors_f16 unit unit/test_safetensors_f16.cpp)
target_compile_definitions(test_safetensors_f16 PRIVATE
  ANOMNOVIC_TORCH_PYTHON="${ANOMNOVIC_TORCH_PYTHON}"
  ANOMNOVIC_F16_TOOL="${PROJECT_SOURCE_DIR}/tools/safetensors_to_f16.py")
# SigLIP (ta4-style) checkpoints: --tokenizer-spm and the SentencePiece class tokenizer.
anomnovic_add_test(test_novic_convert_spm golden golden/test_novic_convert_spm.cpp)
target_link_libraries(test_novic_convert_spm PRIVATE nlohmann_json::nlohmann_json
  anomnovic::component)
target_compile_definitions(test_novic_convert_spm PRIVATE
  ANOMNOVIC_TORCH_PYTHON="${ANOMNOVIC_TORCH_PYTHON}"
  ANOMNOVIC_CONVERTER_PATH="${PROJECT_SOURCE_DIR}/tools/convert_novic_checkpoint.py"
  ANOMNOVIC_MAKE_SPM="${PROJECT_SOURCE_DIR}/tests/support/make_spm_checkpoint.py"
  ANOMNOVIC_NOVIC_FIXTURE_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures/novic-decoder"
  ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
add_dependencies(test_novic_convert_spm anomnovic)

if(ANOMNOVIC_WITH_TORCH)
  anomnovic_add_test(test_torch_mae golden support/torch_mae_smoke.cpp)
  target_link_libraries(test_torch_mae PRIVATE anomnovic_torch_mae ${TORCH_LIBRARIES}
    nlohmann_json::nlohmann_json)
  anomnovic_add_test(test_mae_golden golden golden/test_mae_golden.cpp)
  target_link_libraries(test_mae_golden PRIVATE anomnovic_torch_mae anomnovic::component
    ${TORCH_LIBRARIES})
  # ClipTower (open_clip and timm SigLIP) vs the libtorch reference at real widths.
  anomnovic_add_test(test_tower_torch golden golden/test_tower_torch.cpp)
  target_link_libraries(test_tower_torch PRIVATE anomnovic_torch_clip anomnovic_alloc_counter
    ${TORCH_LIBRARIES})
  anomnovic_add_test(test_tower_convert golden golden/test_tower_convert.cpp)
  target_link_libraries(test_tower_convert PRIVATE anomnovic_torch_clip ${TORCH_LIBRARIES})
  target_compile_definitions(test_tower_convert PRIVATE
    ANOMNOVIC_TORCH_PYTHON="${ANOMNOVIC_TORCH_PYTHON}"
    ANOMNOVIC_CONVERTER_PATH="${PROJECT_SOURCE_DIR}/tools/convert_tower.py"
    ANOMNOVIC_MAKE_CHECKPOINTS="${PROJECT_SOURCE_DIR}/tests/support/make_tower_checkpoints.py")
  anomnovic_add_test(test_mae_convert golden golden/test_mae_convert.cpp)
  target_link_libraries(test_mae_convert PRIVATE anomnovic_torch_mae ${TORCH_LIBRARIES})
  target_compile_definitions(test_mae_convert PRIVATE
    ANOMNOVIC_TORCH_PYTHON="${ANOMNOVIC_TORCH_PYTHON}"
    ANOMNOVIC_CONVERTER_PATH="${PROJECT_SOURCE_DIR}/tools/convert_mae_checkpoint.py")
endif()

# libFuzzer target for the safetensors reader (clang only; off by default). The reader's
# sources are compiled into the target so that they carry the fuzzer's coverage hooks.
option(ANOMNOVIC_BUILD_FUZZ "Build libFuzzer targets (needs clang)" OFF)
if(ANOMNOVIC_BUILD_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "ANOMNOVIC_BUILD_FUZZ needs clang (libFuzzer)")
  endif()
  add_executable(fuzz_safetensors fuzz/fuzz_safetensors.cpp
    ${PROJECT_SOURCE_DIR}/runtime/src/safetensors.cpp ${PROJECT_SOURCE_DIR}/runtime/src/status.cpp)
  target_include_directories(fuzz_safetensors PRIVATE ${PROJECT_SOURCE_DIR}/runtime/include)
  target_link_libraries(fuzz_safetensors PRIVATE nlohmann_json::nlohmann_json)
  target_compile_options(fuzz_safetensors PRIVATE -fsanitize=fuzzer,address,undefined
    -fno-sanitize-recover=undefined)
  target_link_options(fuzz_safetensors PRIVATE -fsanitize=fuzzer,address,undefined)
endif()

# ROS <-> DDS names (no Fast DDS needed).
anomnovic_add_test(test_ros_names unit unit/test_ros_names.cpp)
target_link_libraries(test_ros_names PRIVATE anomnovic::idl_names)
# Real Fast DDS loopback with the generated ROS 2 types and qos/profiles.xml.
if(ANOMNOVIC_WITH_DDS)
  anomnovic_add_test(test_dds_loopback dds dds/test_loopback.cpp)
  target_link_libraries(test_dds_loopback PRIVATE anomnovic::idl anomnovic::qos)
  target_compile_definitions(test_dds_loopback PRIVATE
    ANOMNOVIC_QOS_PROFILES_FILE="${ANOMNOVIC_QOS_PROFILES_FILE}"
    ANOMNOVIC_SECURITY_SCRIPT="${PROJECT_SOURCE_DIR}/tools/make_dds_security.sh")
  # The DDS component: images -> detections, bad frames, overload, no allocation, YAML config.
  anomnovic_add_test(test_dds_component dds dds/test_component.cpp)
  target_link_libraries(test_dds_component PRIVATE anomnovic_component_dds anomnovic_alloc_counter)
  target_compile_definitions(test_dds_component PRIVATE ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>"
    ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures")
  add_dependencies(test_dds_component anomnovic)
  # Recovery without restarting the component: camera writer/process restart, late and
  # rejoining subscribers.
  anomnovic_add_test(test_dds_recovery dds dds/test_recovery.cpp)
  target_link_libraries(test_dds_recovery PRIVATE anomnovic_component_dds)
  target_compile_definitions(test_dds_recovery PRIVATE ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
  add_dependencies(test_dds_recovery anomnovic)
  # DDS Security through the component's YAML (security: section), same-CA vs unsecured peers.
  anomnovic_add_test(test_dds_security dds dds/test_security.cpp)
  target_link_libraries(test_dds_security PRIVATE anomnovic_component_dds)
  target_compile_definitions(test_dds_security PRIVATE
    ANOMNOVIC_SECURITY_SCRIPT="${PROJECT_SOURCE_DIR}/tools/make_dds_security.sh")
  # anomnovic play --video: an MJPG .avi written with cv::VideoWriter -> sensor_msgs/Image.
  anomnovic_add_test(test_dds_play_video dds dds/test_play_video.cpp)
  target_link_libraries(test_dds_play_video PRIVATE anomnovic_component_dds opencv_core
    opencv_videoio)
  target_include_directories(test_dds_play_video SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(test_dds_play_video PRIVATE ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>"
    ANOMNOVIC_DATA_DIR="${PROJECT_SOURCE_DIR}/data")
  add_dependencies(test_dds_play_video anomnovic anomnovic-train)  # play --workspace runs it
  # health.latency_budget_ms: DEGRADED (health, diagnostics) with a tiny budget, OK with a huge one.
  anomnovic_add_test(test_dds_budget dds dds/test_budget.cpp)
  target_link_libraries(test_dds_budget PRIVATE anomnovic_component_dds)
  # anomnovic bench dds end to end (short), with a separate play process.
  if(ANOMNOVIC_BUILD_BENCH)
    anomnovic_add_test(test_bench_dds dds dds/test_bench_dds.cpp)
    target_link_libraries(test_bench_dds PRIVATE nlohmann_json::nlohmann_json)
    target_compile_definitions(test_bench_dds PRIVATE ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>"
      ANOMNOVIC_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
    add_dependencies(test_bench_dds anomnovic anomnovic-bench)
  endif()
  # CycloneDDS interop (only where Cyclone DDS and idlc are installed: idl/cyclone/).
  if(TARGET anomnovic_idl_cyclone)
    enable_language(C)
    anomnovic_add_test(test_dds_cyclone dds dds/test_cyclone.cpp)
    target_link_libraries(test_dds_cyclone PRIVATE anomnovic_component_dds anomnovic_idl_cyclone)
  endif()
endif()

if(ANOMNOVIC_WITH_TORCH)
  # Training side (issue 4): loss, schedules, pasting invariants, a resumable smoke run.
  anomnovic_add_test(test_mae_train unit training/test_mae_train.cpp)
  target_link_libraries(test_mae_train PRIVATE anomnovic_mae_train nlohmann_json::nlohmann_json)
  # Demo classifier (issue 5): libtorch decoder vs runtime, learned BPE, resumable smoke run.
  anomnovic_add_test(test_classifier_train training training/test_classifier_train.cpp)
  target_link_libraries(test_classifier_train PRIVATE anomnovic_classifier_train
    nlohmann_json::nlohmann_json)
  # The shipped demo classifier; floors from models/demo-classifier-s/MODEL_CARD.md (seed 777
  # measured top-5 0.727 seen objects / 0.102 held-out images; an untrained model scores ~0).
  anomnovic_add_test(test_shipped_classifier model training/test_shipped_classifier.cpp)
  target_link_libraries(test_shipped_classifier PRIVATE anomnovic_classifier_train
    nlohmann_json::nlohmann_json)
  target_compile_definitions(test_shipped_classifier PRIVATE
    ANOMNOVIC_MODEL_DIR="${PROJECT_SOURCE_DIR}/models/demo-classifier-s"
    ANOMNOVIC_DATA_DIR="${PROJECT_SOURCE_DIR}/data"
    ANOMNOVIC_MIN_SEEN_TOP5=0.55 ANOMNOVIC_MIN_HELDOUT_TOP5=0.03
    ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>")
  add_dependencies(test_shipped_classifier anomnovic)
endif()

# The localizer's learned score: its logistic fit (anomnovic-train localize, step 11).
anomnovic_add_test(test_logistic_fit unit unit/test_logistic_fit.cpp)
target_link_libraries(test_logistic_fit PRIVATE anomnovic_workspace)
# ... and its learned pool score: boosted trees (XGBoost) converted for the Localizer.
anomnovic_add_test(test_tree_fit unit unit/test_tree_fit.cpp)
target_link_libraries(test_tree_fit PRIVATE anomnovic_tree_fit)

# Synthetic workspace renderer (issue 4): camera model, table mask, GT boxes, the CLI.
anomnovic_add_test(test_workspace unit unit/test_workspace.cpp)
target_link_libraries(test_workspace PRIVATE anomnovic_workspace opencv_calib3d
  nlohmann_json::nlohmann_json)
target_compile_definitions(test_workspace PRIVATE
  ANOMNOVIC_TRAIN_PATH="$<TARGET_FILE:anomnovic-train>")
add_dependencies(test_workspace anomnovic-train)

# The shipped workspace model end to end (issue 4): fresh test scenes -> detect -> eval.
# Floors: models/workspace-mae-s/MODEL_CARD.md's measured AP50 0.889 / AP 0.567 on these 20 scenes
# (0.841 / 0.518 on the 200 test scenes) minus a margin; session 14's model scores 0.867 / 0.573
# here, session 8's files 0.801 / 0.492, session 7's (no variants) 0.699 / 0.376, session 6's files (70 epochs, no learned score)
# 0.596 / 0.295, session 4's one-pass thresholds 0.342 / 0.133, a broken or random model ~0.
anomnovic_add_test(test_shipped_model model training/test_shipped_model.cpp)
target_link_libraries(test_shipped_model PRIVATE nlohmann_json::nlohmann_json)
target_compile_definitions(test_shipped_model PRIVATE
  ANOMNOVIC_CLI_PATH="$<TARGET_FILE:anomnovic>"
  ANOMNOVIC_TRAIN_PATH="$<TARGET_FILE:anomnovic-train>"
  ANOMNOVIC_MODEL_DIR="${PROJECT_SOURCE_DIR}/models/workspace-mae-s"
  ANOMNOVIC_DATA_DIR="${PROJECT_SOURCE_DIR}/data"
  ANOMNOVIC_MIN_AP50=0.86 ANOMNOVIC_MIN_AP=0.53)
add_dependencies(test_shipped_model anomnovic anomnovic-train)
