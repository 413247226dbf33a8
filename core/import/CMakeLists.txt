add_library(hvr_import STATIC gltf_import.cpp mano_import.cpp official_import.cpp)
target_link_libraries(hvr_import PUBLIC hvr_avatar PRIVATE nlohmann_json::nlohmann_json)
