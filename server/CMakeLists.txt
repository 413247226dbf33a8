find_package(gRPC CONFIG REQUIRED)
# The HTTP side port (metrics, health): Debian's libcpp-httplib-dev, a small, well-kept embedded server.
find_package(PkgConfig REQUIRED)
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
# The viewer page (server/viewer/index.html) is compiled into the binary.
add_custom_command(OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/viewer_page.cpp
  COMMAND ${CMAKE_COMMAND} -DIN=${CMAKE_CURRENT_SOURCE_DIR}/viewer/index.html -DOUT=${CMAKE_CURRENT_BINARY_DIR}/viewer_page.cpp
          -P ${CMAKE_CURRENT_SOURCE_DIR}/embed_page.cmake
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/viewer/index.html ${CMAKE_CURRENT_SOURCE_DIR}/embed_page.cmake
  COMMENT "Embedding the viewer page")
add_library(hvr_server_lib STATIC service.cpp render_rpcs.cpp render_live.cpp registry.cpp appearance_store.cpp admission.cpp auth.cpp metrics.cpp http.cpp web.cpp ${CMAKE_CURRENT_BINARY_DIR}/viewer_page.cpp)
target_include_directories(hvr_server_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr_server_lib PUBLIC hvr_core hvr_api gRPC::grpc++ TBB::tbb PRIVATE OpenSSL::Crypto PkgConfig::HTTPLIB)
add_executable(hvr-server main.cpp)
target_link_libraries(hvr-server PRIVATE hvr_server_lib gRPC::grpc++_reflection CLI11::CLI11)
