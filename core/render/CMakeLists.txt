add_library(hvr_render STATIC frame_state.cpp frame_cache.cpp neural_render.cpp proxy_shell.cpp mesh_render.cpp mesh_export.cpp)
target_link_libraries(hvr_render PUBLIC hvr_avatar hvr_image TBB::tbb PRIVATE nlohmann_json::nlohmann_json)
# Mesh export: OpenVDB's volume-to-mesh from Debian's libopenvdb-dev - a well-kept, widely used
# level-set library instead of a hand-written marching-cubes table.
find_path(OPENVDB_INCLUDE_DIR openvdb/openvdb.h REQUIRED)
find_library(OPENVDB_LIBRARY openvdb REQUIRED)
target_include_directories(hvr_render PRIVATE ${OPENVDB_INCLUDE_DIR})
target_link_libraries(hvr_render PRIVATE ${OPENVDB_LIBRARY})
