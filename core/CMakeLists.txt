add_library(hvr_core STATIC
  error.cpp
  default_assets.cpp
  safetensors.cpp
  hand_model.cpp
  mano_hd.cpp
  pose.cpp
  camera.cpp
  image_io.cpp
  mesh_render.cpp
  synth.cpp
  gltf_import.cpp
  zip_reader.cpp
  pickle.cpp
  torch_checkpoint.cpp
  npy.cpp
  avatar.cpp
  frame_state.cpp
  frame_cache.cpp
  neural_render.cpp
  proxy_shell.cpp
  mano_import.cpp
  official_import.cpp
  interhand.cpp
  metrics.cpp
  mesh_export.cpp
  version.cpp
)
target_include_directories(hvr_core PUBLIC ${PROJECT_SOURCE_DIR})
# The commit of the source tree, refreshed at every build (cmake/git_version.cmake).
add_custom_target(hvr_git_version
  COMMAND ${CMAKE_COMMAND} -DSRC=${PROJECT_SOURCE_DIR} -DOUT=${CMAKE_CURRENT_BINARY_DIR}/generated/hvr_git_version.h
          -P ${PROJECT_SOURCE_DIR}/cmake/git_version.cmake
  BYPRODUCTS ${CMAKE_CURRENT_BINARY_DIR}/generated/hvr_git_version.h)
add_dependencies(hvr_core hvr_git_version)
target_include_directories(hvr_core PRIVATE ${CMAKE_CURRENT_BINARY_DIR}/generated)
set_source_files_properties(version.cpp PROPERTIES COMPILE_DEFINITIONS "HVR_VERSION=\"${PROJECT_VERSION}\""
                            OBJECT_DEPENDS ${CMAKE_CURRENT_BINARY_DIR}/generated/hvr_git_version.h)
# Mesh export (core/mesh_export): OpenVDB's volume-to-mesh from Debian's libopenvdb-dev - a well-kept,
# widely used level-set library instead of a hand-written marching-cubes table.
find_path(OPENVDB_INCLUDE_DIR openvdb/openvdb.h REQUIRED)
find_library(OPENVDB_LIBRARY openvdb REQUIRED)
target_include_directories(hvr_core PRIVATE ${OPENVDB_INCLUDE_DIR})
target_link_libraries(hvr_core PRIVATE ${OPENVDB_LIBRARY})
target_link_libraries(hvr_core
  PUBLIC hvr_kernels Eigen3::Eigen TBB::tbb nlohmann_json::nlohmann_json
  PRIVATE embree OpenEXR::OpenEXR Imath::Imath PNG::PNG ${TURBOJPEG_LIBRARY} ZLIB::ZLIB OpenSSL::Crypto)
target_include_directories(hvr_core PRIVATE ${TURBOJPEG_INCLUDE_DIR})
# The shipped assets of this source tree (core/default_assets: the default avatar, hands and poses).
set_source_files_properties(default_assets.cpp PROPERTIES COMPILE_DEFINITIONS HVR_SOURCE_ASSETS_DIR="${PROJECT_SOURCE_DIR}/assets")
