add_executable(hvr main.cpp remote.cpp train_data.cpp progress.cpp)
target_include_directories(hvr PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr PRIVATE hvr_core hvr_api CLI11::CLI11 TBB::tbb ZLIB::ZLIB)
