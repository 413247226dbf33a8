add_library(hvr_formats STATIC safetensors.cpp zip_reader.cpp pickle.cpp torch_checkpoint.cpp npy.cpp tinygltf.cpp)
target_link_libraries(hvr_formats PUBLIC hvr_base PRIVATE nlohmann_json::nlohmann_json ZLIB::ZLIB OpenSSL::Crypto)
