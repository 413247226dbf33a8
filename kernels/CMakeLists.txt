# Pure numeric kernels: plain arrays / Eigen maps, no I/O, no logging.
add_library(hvr_kernels STATIC
  mlp.cpp
  pairof.cpp
  shading.cpp
  knn.cpp
  gemm.cpp
  gemm_avx512.cpp
)
target_include_directories(hvr_kernels PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr_kernels PUBLIC Eigen3::Eigen)

# oneDNN (Debian libdnnl-dev) for the GEMMs: JIT-compiled for the CPU it runs on (AVX2 / AVX-512 /
# AVX512-BF16 / AMX) while the rest of hvr stays on the pinned x86-64-v3 baseline.
# (Debian's dnnl-config.cmake insists on OpenCL, which the CPU engine never uses: find the library directly.)
find_library(HVR_DNNL_LIB dnnl)
find_path(HVR_DNNL_INC oneapi/dnnl/dnnl.hpp)
if(HVR_DNNL_LIB AND HVR_DNNL_INC)
  target_include_directories(hvr_kernels PRIVATE ${HVR_DNNL_INC})
  target_link_libraries(hvr_kernels PUBLIC ${HVR_DNNL_LIB} gomp)
  target_compile_definitions(hvr_kernels PUBLIC HVR_HAVE_DNNL)
  message(STATUS "hvr: oneDNN GEMMs (${HVR_DNNL_LIB})")
else()
  message(WARNING "hvr: oneDNN (libdnnl-dev) not found: GEMMs fall back to Eigen (x86-64-v3)")
endif()
