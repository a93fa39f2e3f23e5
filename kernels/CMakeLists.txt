# anomnovic::kernels: SIMD compute kernels, a scalar reference for each, runtime ISA dispatch.
# Per-ISA files get their own compile flags; everything else is built for baseline x86-64.
add_library(anomnovic_kernels STATIC
  src/cpu_features.cpp
  src/dispatch.cpp
  src/attention.cpp
  src/patchify.cpp
  src/ref/gemm_ref.cpp
  src/ref/ops_ref.cpp
  src/gemm_f32_avx2.cpp
  src/ops_f32_avx2.cpp
  src/gemm_f32_avx512.cpp
  src/ops_f32_avx512.cpp
)
add_library(anomnovic::kernels ALIAS anomnovic_kernels)
target_include_directories(anomnovic_kernels PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:include>)
target_include_directories(anomnovic_kernels PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_compile_options(anomnovic_kernels PRIVATE ${ANOMNOVIC_WARNINGS})
set_target_properties(anomnovic_kernels PROPERTIES POSITION_INDEPENDENT_CODE ON)

# The scalar reference is the oracle: no FMA contraction, so a difference means a bug.
set_source_files_properties(src/ref/gemm_ref.cpp src/ref/ops_ref.cpp
  PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")
set_source_files_properties(src/gemm_f32_avx2.cpp src/ops_f32_avx2.cpp
  PROPERTIES COMPILE_OPTIONS "-mavx2;-mfma;-mf16c")
set_source_files_properties(src/gemm_f32_avx512.cpp src/ops_f32_avx512.cpp
  PROPERTIES COMPILE_OPTIONS "-mavx512f;-mavx512bw;-mavx512dq;-mavx512vl;-mavx2;-mfma;-mf16c")
