# What the CLI's commands share and tests or fuzzers call directly (no gRPC calls, no main).
add_library(hvr_client_lib STATIC batch_job.cpp)
target_include_directories(hvr_client_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr_client_lib PUBLIC hvr_api hvr_core)

add_executable(hvr main.cpp render_args.cpp cmd_render.cpp cmd_import.cpp cmd_bench.cpp cmd_mesh.cpp cmd_hd.cpp cmd_sequence.cpp cmd_live.cpp
               cmd_appearance.cpp cmd_batch.cpp cmd_eval.cpp cmd_avatars.cpp cmd_calibrate.cpp cmd_info.cpp remote.cpp batch.cpp train_data.cpp progress.cpp)
target_include_directories(hvr PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr PRIVATE hvr_client_lib hvr_core hvr_api CLI11::CLI11 TBB::tbb ZLIB::ZLIB)
