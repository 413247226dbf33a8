add_library(hvr_data STATIC interhand.cpp synth.cpp)
target_link_libraries(hvr_data PUBLIC hvr_render PRIVATE nlohmann_json::nlohmann_json)
