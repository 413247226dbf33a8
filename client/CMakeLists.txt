add_executable(hvr main.cpp remote.cpp train_data.cpp)
target_include_directories(hvr PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr PRIVATE hvr_core hvr_api CLI11::CLI11 TBB::tbb ZLIB::ZLIB)
# hvr bench's defaults: the committed default avatar and the README demo pose of this source tree.
target_compile_definitions(hvr PRIVATE
  HVR_DEFAULT_AVATAR="${PROJECT_SOURCE_DIR}/assets/avatars/default_right.avatar.safetensors"
  HVR_DEFAULT_POSE="${PROJECT_SOURCE_DIR}/assets/poses/demo.pose.json")
