find_package(GTest CONFIG REQUIRED)
find_package(Python3 COMPONENTS Interpreter)

add_executable(hvr_tests
  synthetic.cpp
  test_safetensors.cpp
  test_hand_model.cpp
  test_mano_hd.cpp
  test_default_hand.cpp
  test_mesh_render.cpp
  test_conformance.cpp
)
target_link_libraries(hvr_tests PRIVATE hvr_core GTest::gtest_main TBB::tbb)
target_compile_definitions(hvr_tests PRIVATE
  HVR_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  HVR_BINARY_DIR="${PROJECT_BINARY_DIR}")
include(GoogleTest)
gtest_discover_tests(hvr_tests WORKING_DIRECTORY ${PROJECT_BINARY_DIR} DISCOVERY_TIMEOUT 60)
