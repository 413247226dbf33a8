# The public API: generated code builds once into one library, linked only by server and client.
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
set(GEN ${CMAKE_CURRENT_BINARY_DIR}/gen)
file(MAKE_DIRECTORY ${GEN}/hvr/v1)
add_custom_command(
  OUTPUT ${GEN}/hvr/v1/hvr.pb.cc ${GEN}/hvr/v1/hvr.pb.h ${GEN}/hvr/v1/hvr.grpc.pb.cc ${GEN}/hvr/v1/hvr.grpc.pb.h
  COMMAND protobuf::protoc --cpp_out=${GEN} --grpc_out=${GEN}
          --plugin=protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin> -I ${CMAKE_CURRENT_SOURCE_DIR} hvr/v1/hvr.proto
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/hvr/v1/hvr.proto)
add_library(hvr_proto STATIC ${GEN}/hvr/v1/hvr.pb.cc ${GEN}/hvr/v1/hvr.grpc.pb.cc)
target_include_directories(hvr_proto SYSTEM PUBLIC ${GEN})
target_compile_options(hvr_proto PRIVATE -w)
target_link_libraries(hvr_proto PUBLIC gRPC::grpc++ protobuf::libprotobuf)

# Conversions between the API and core types, shared by server and client.
add_library(hvr_api STATIC edit.cpp request.cpp status.cpp)
target_include_directories(hvr_api PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr_api PUBLIC hvr_proto hvr_core)
