add_library(hvr_avatar STATIC avatar.cpp)
target_link_libraries(hvr_avatar PUBLIC hvr_hand PRIVATE TBB::tbb nlohmann_json::nlohmann_json)
