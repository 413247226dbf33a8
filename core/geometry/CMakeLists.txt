add_library(hvr_geometry STATIC camera.cpp mesh_query.cpp)
target_link_libraries(hvr_geometry PUBLIC hvr_base embree TBB::tbb PRIVATE nlohmann_json::nlohmann_json)
