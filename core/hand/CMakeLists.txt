add_library(hvr_hand STATIC hand_model.cpp mano_hd.cpp pose.cpp)
target_link_libraries(hvr_hand PUBLIC hvr_formats hvr_geometry PRIVATE TBB::tbb nlohmann_json::nlohmann_json)
