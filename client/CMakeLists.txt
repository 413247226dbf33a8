add_executable(hvr main.cpp)
target_link_libraries(hvr PRIVATE hvr_core CLI11::CLI11 TBB::tbb)
