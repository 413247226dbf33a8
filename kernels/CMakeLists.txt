# Pure numeric kernels: plain arrays / Eigen maps, no I/O, no logging.
add_library(hvr_kernels STATIC
  mlp.cpp
  pairof.cpp
  shading.cpp
  knn.cpp
)
target_include_directories(hvr_kernels PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr_kernels PUBLIC Eigen3::Eigen)
