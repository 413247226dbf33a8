cmake_minimum_required(VERSION 3.25)
project(hvr VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

# Pinned ISA baseline: never -march=native in what ships.
set(HVR_ISA "x86-64-v3" CACHE STRING "ISA baseline passed to -march (x86-64-v3 = AVX2+FMA)")
set(HVR_SANITIZE "" CACHE STRING "Sanitizers, e.g. address,undefined")
option(HVR_BUILD_TESTS "Build the test suite" ON)

add_compile_options(-march=${HVR_ISA} -Wall -Wextra -Wpedantic -Wno-unused-parameter)
set(CMAKE_CXX_FLAGS_RELEASE "-O3 -DNDEBUG")
add_compile_definitions(EIGEN_DONT_PARALLELIZE EIGEN_MPL2_ONLY)
if(HVR_SANITIZE)
  add_compile_options(-fsanitize=${HVR_SANITIZE} -fno-omit-frame-pointer)
  add_link_options(-fsanitize=${HVR_SANITIZE})
endif()
# Fuzzing: every library is built with libFuzzer's coverage instrumentation (not only the target file),
# so the fuzzer sees the parsers' branches.
option(HVR_FUZZ "Build libFuzzer targets (needs clang)" OFF)
if(HVR_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "HVR_FUZZ needs clang (CXX=clang++)")
  endif()
  add_compile_options(-fsanitize=fuzzer-no-link)
endif()

find_package(Eigen3 3.4 CONFIG REQUIRED)
find_package(TBB CONFIG REQUIRED)
find_package(embree 3 CONFIG REQUIRED)
find_package(OpenEXR CONFIG REQUIRED)
find_package(Imath CONFIG REQUIRED)
# 8-bit images (PNG previews, training images): libpng and TurboJPEG, not OpenImageIO, whose runtime
# (LLVM, GDAL, OpenVDB, Mesa...) would make the container image five times larger (docs/deploy.md).
find_package(PNG REQUIRED)
find_library(TURBOJPEG_LIBRARY turbojpeg REQUIRED)
find_path(TURBOJPEG_INCLUDE_DIR turbojpeg.h REQUIRED)
find_package(nlohmann_json CONFIG REQUIRED)
find_package(CLI11 CONFIG REQUIRED)
find_package(ZLIB REQUIRED)
find_package(OpenSSL REQUIRED)  # SHA-256 digests of the safetensors files hvr writes (core/formats/safetensors.cpp)

add_subdirectory(kernels)
add_subdirectory(core)
add_subdirectory(proto)
add_subdirectory(server)
add_subdirectory(client)

if(HVR_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()

# libFuzzer targets for the parsers of untrusted input (clang only): tools/fuzz.sh builds and runs them.
if(HVR_FUZZ)
  foreach(t pickle zip safetensors npy json gltf image)
    add_executable(fuzz_${t} tests/fuzz/fuzz_${t}.cpp)
    target_compile_options(fuzz_${t} PRIVATE -fsanitize=fuzzer)
    target_link_options(fuzz_${t} PRIVATE -fsanitize=fuzzer)
    target_link_libraries(fuzz_${t} PRIVATE hvr_core)
  endforeach()
  # InterHand2.6M annotations against a synthetic MANO-layout hand.
  add_executable(fuzz_interhand tests/fuzz/fuzz_interhand.cpp tests/common/synthetic.cpp)
  target_compile_options(fuzz_interhand PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_interhand PRIVATE -fsanitize=fuzzer)
  target_link_libraries(fuzz_interhand PRIVATE hvr_core)
  # Batch job documents (the client's parser; no rendering, no network).
  add_executable(fuzz_batch tests/fuzz/fuzz_batch.cpp)
  target_compile_options(fuzz_batch PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_batch PRIVATE -fsanitize=fuzzer)
  target_link_libraries(fuzz_batch PRIVATE hvr_client_lib)
  # Structure-aware: RenderRequest messages through the server's validation (custom protobuf mutator).
  add_executable(fuzz_request tests/fuzz/fuzz_request.cpp)
  target_compile_options(fuzz_request PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_request PRIVATE -fsanitize=fuzzer)
  target_link_libraries(fuzz_request PRIVATE hvr_server_lib)
endif()
