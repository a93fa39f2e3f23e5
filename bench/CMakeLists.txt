# anomnovic-bench: kernel and model benchmarks. `anomnovic bench ...` runs it. It links the
# comparison libraries (OpenBLAS, Eigen, libtorch); the runtime never does.
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_library(OPENBLAS_LIBRARY NAMES openblas REQUIRED)
find_path(OPENBLAS_INCLUDE_DIR NAMES cblas.h PATH_SUFFIXES openblas REQUIRED)

add_executable(anomnovic-bench
  main.cpp
  stats.cpp
  peak.cpp
  bench_kernels.cpp
  bench_mae.cpp
  machine.cpp
)
target_include_directories(anomnovic-bench PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}
  ${PROJECT_SOURCE_DIR}/tests/support ${OPENBLAS_INCLUDE_DIR})
target_link_libraries(anomnovic-bench PRIVATE anomnovic::runtime CLI11::CLI11
  nlohmann_json::nlohmann_json Eigen3::Eigen ${OPENBLAS_LIBRARY})
target_compile_options(anomnovic-bench PRIVATE ${ANOMNOVIC_WARNINGS})
if(ANOMNOVIC_WITH_TORCH AND TARGET anomnovic_torch_mae)
  target_compile_definitions(anomnovic-bench PRIVATE ANOMNOVIC_BENCH_WITH_TORCH=1)
  target_link_libraries(anomnovic-bench PRIVATE anomnovic_torch_mae ${TORCH_LIBRARIES})
endif()
# Eigen is header-only: its SIMD level is the compile flags'. Build the kernel bench (the only
# place Eigen runs) for AVX-512 so the comparison is fair; it needs an AVX-512 CPU to run.
set_source_files_properties(bench_kernels.cpp
  PROPERTIES COMPILE_OPTIONS "-mavx512f;-mavx512bw;-mavx512dq;-mavx512vl;-mavx2;-mfma")
