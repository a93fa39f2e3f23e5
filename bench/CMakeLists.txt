# anomnovic-bench: kernel and model benchmarks. `anomnovic bench ...` runs it. It links the
# comparison libraries (OpenBLAS, Eigen, libtorch); the runtime never does.
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_library(OPENBLAS_LIBRARY NAMES openblas REQUIRED)
find_path(OPENBLAS_INCLUDE_DIR NAMES cblas.h PATH_SUFFIXES openblas REQUIRED)

find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
if(ANOMNOVIC_BUILD_TESTS)
  find_package(GTest REQUIRED)  # imported targets are per directory: the bench tests below need it
endif()

# The output format every bench shares (report.hpp): statistics, machine facts, table, JSON,
# PNG plots.
add_library(anomnovic_bench_report STATIC stats.cpp machine.cpp report.cpp)
target_include_directories(anomnovic_bench_report PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_include_directories(anomnovic_bench_report SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(anomnovic_bench_report PUBLIC anomnovic::runtime
  nlohmann_json::nlohmann_json ${OpenCV_LIBS})
target_compile_options(anomnovic_bench_report PRIVATE ${ANOMNOVIC_WARNINGS})
if(ANOMNOVIC_BUILD_TESTS AND COMMAND anomnovic_add_test)
  anomnovic_add_test(test_bench_report unit ${PROJECT_SOURCE_DIR}/tests/unit/test_bench_report.cpp)
  target_link_libraries(test_bench_report PRIVATE anomnovic_bench_report)
endif()

add_executable(anomnovic-bench
  main.cpp
  peak.cpp
  bench_kernels.cpp
  bench_mae.cpp
  ort_baseline.cpp
  bench_pipeline.cpp
  torch_baseline.cpp
  torch_decoder.cpp  # NOVIC decoder in libtorch (bench tower --decoder, bench pipeline)
  ${PROJECT_SOURCE_DIR}/tests/support/alloc_counter.cpp  # heap calls per frame (bench pipeline)
)
target_include_directories(anomnovic-bench PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}
  ${PROJECT_SOURCE_DIR}/tests/support ${OPENBLAS_INCLUDE_DIR})
target_link_libraries(anomnovic-bench PRIVATE anomnovic::runtime anomnovic_bench_report CLI11::CLI11
  nlohmann_json::nlohmann_json Eigen3::Eigen ${OPENBLAS_LIBRARY})
target_compile_options(anomnovic-bench PRIVATE ${ANOMNOVIC_WARNINGS})
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)  # bench pipeline --video
target_link_libraries(anomnovic-bench PRIVATE anomnovic::component ${OpenCV_LIBS})
if(ANOMNOVIC_WITH_DDS)  # bench pipeline --config (the component's YAML), Detection2DArray CDR
  target_link_libraries(anomnovic-bench PRIVATE anomnovic_component_dds)
  target_compile_definitions(anomnovic-bench PRIVATE ANOMNOVIC_BENCH_WITH_DDS=1)
endif()
if(ANOMNOVIC_BUILD_TESTS AND COMMAND anomnovic_add_test)
  # test_bench_pipeline: `bench pipeline` on a tiny random MAE; its JSON against the schema.
  anomnovic_add_test(test_bench_pipeline bench-smoke
    ${PROJECT_SOURCE_DIR}/tests/unit/test_bench_pipeline.cpp)
  target_link_libraries(test_bench_pipeline PRIVATE anomnovic::component
    nlohmann_json::nlohmann_json ${OpenCV_LIBS})
  target_include_directories(test_bench_pipeline PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
  target_include_directories(test_bench_pipeline SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(test_bench_pipeline PRIVATE
    ANOMNOVIC_BENCH_PATH="$<TARGET_FILE:anomnovic-bench>" ANOMNOVIC_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    ANOMNOVIC_FIXTURES_DIR="${PROJECT_SOURCE_DIR}/../shared/fixtures")
  if(ANOMNOVIC_WITH_TORCH AND TARGET anomnovic_torch_mae)
    target_compile_definitions(test_bench_pipeline PRIVATE ANOMNOVIC_BENCH_WITH_TORCH=1)
  endif()
  if(ANOMNOVIC_WITH_DDS)
    target_compile_definitions(test_bench_pipeline PRIVATE ANOMNOVIC_BENCH_WITH_DDS=1)
  endif()
  add_dependencies(test_bench_pipeline anomnovic-bench)
endif()
if(ANOMNOVIC_WITH_TORCH AND TARGET anomnovic_torch_mae)
  target_compile_definitions(anomnovic-bench PRIVATE ANOMNOVIC_BENCH_WITH_TORCH=1)
  target_link_libraries(anomnovic-bench PRIVATE anomnovic_torch_mae ${TORCH_LIBRARIES})
endif()
# bench tower (bench_tower.hpp): CLIP towers and the NOVIC decoder per crop, libtorch towers.
target_sources(anomnovic-bench PRIVATE bench_tower.cpp)
if(ANOMNOVIC_WITH_TORCH AND TARGET anomnovic_torch_clip)
  target_link_libraries(anomnovic-bench PRIVATE anomnovic_torch_clip)
endif()
# ONNX Runtime baseline of `bench mae` (docs/onnxruntime.md): compiled only with the C API
# headers (tools/fetch-onnxruntime.sh puts them in third_party/onnxruntime/include, the default);
# the library itself is dlopen()ed at run time, so nothing links against it.
set(ANOMNOVIC_ORT_INCLUDE_DIR "" CACHE PATH
  "Directory of onnxruntime_c_api.h for the bench's ONNX Runtime baseline (empty: third_party/onnxruntime/include if there; OFF: none)")
set(_anomnovic_ort_include "${ANOMNOVIC_ORT_INCLUDE_DIR}")
if("${ANOMNOVIC_ORT_INCLUDE_DIR}" STREQUAL "" AND EXISTS "${PROJECT_SOURCE_DIR}/third_party/onnxruntime/include/onnxruntime_c_api.h")
  set(_anomnovic_ort_include "${PROJECT_SOURCE_DIR}/third_party/onnxruntime/include")
endif()
if(_anomnovic_ort_include)
  if(NOT EXISTS "${_anomnovic_ort_include}/onnxruntime_c_api.h")
    message(FATAL_ERROR "ANOMNOVIC_ORT_INCLUDE_DIR=${_anomnovic_ort_include}: no onnxruntime_c_api.h there")
  endif()
  message(STATUS "bench: ONNX Runtime baseline built with headers from ${_anomnovic_ort_include}")
  target_include_directories(anomnovic-bench SYSTEM PRIVATE "${_anomnovic_ort_include}")
  target_compile_definitions(anomnovic-bench PRIVATE ANOMNOVIC_BENCH_WITH_ORT=1)
  target_link_libraries(anomnovic-bench PRIVATE ${CMAKE_DL_LIBS})
  # test_ort_baseline: our MAE against its ONNX export run by ONNX Runtime; skips at run time
  # without the library or python3-onnx.
  set(ANOMNOVIC_ORT_LIBRARY "${PROJECT_SOURCE_DIR}/third_party/onnxruntime/lib/libonnxruntime.so.1"
    CACHE FILEPATH "libonnxruntime for test_ort_baseline")
  if(ANOMNOVIC_BUILD_TESTS AND COMMAND anomnovic_add_test)
    include(GoogleTest)
    anomnovic_add_test(test_ort_baseline golden
      ${PROJECT_SOURCE_DIR}/tests/golden/test_ort_baseline.cpp ort_baseline.cpp)
    target_include_directories(test_ort_baseline SYSTEM PRIVATE "${_anomnovic_ort_include}")
    target_include_directories(test_ort_baseline PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}
      ${PROJECT_SOURCE_DIR}/tests/support)
    target_compile_definitions(test_ort_baseline PRIVATE ANOMNOVIC_BENCH_WITH_ORT=1
      ANOMNOVIC_ORT_LIBRARY="${ANOMNOVIC_ORT_LIBRARY}" ANOMNOVIC_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
    target_link_libraries(test_ort_baseline PRIVATE ${CMAKE_DL_LIBS})
  endif()
else()
  message(STATUS "bench: ONNX Runtime baseline not built (no ANOMNOVIC_ORT_INCLUDE_DIR)")
endif()
# Eigen is header-only: its SIMD level is the compile flags'. Build the kernel bench (the only
# place Eigen runs) for AVX-512 so the comparison is fair; it needs an AVX-512 CPU to run.
set_source_files_properties(bench_kernels.cpp
  PROPERTIES COMPILE_OPTIONS "-mavx512f;-mavx512bw;-mavx512dq;-mavx512vl;-mavx2;-mfma")
# bench dds (bench_dds.hpp): the DDS component end to end over loopback DDS, with `anomnovic play`
# as a separate process; fixed-bucket latency histogram (histogram.hpp).
if(ANOMNOVIC_WITH_DDS)
  target_sources(anomnovic-bench PRIVATE bench_dds.cpp histogram.cpp)
  target_link_libraries(anomnovic-bench PRIVATE anomnovic_component_dds ${OpenCV_LIBS})
  target_compile_definitions(anomnovic-bench PRIVATE ANOMNOVIC_BENCH_DDS=1)
endif()
