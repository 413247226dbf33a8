add_library(hvr_base STATIC error.cpp version.cpp default_assets.cpp json.cpp)
target_include_directories(hvr_base PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(hvr_base PUBLIC hvr_kernels Eigen3::Eigen nlohmann_json::nlohmann_json)
# The commit of the source tree, refreshed at every build (cmake/git_version.cmake).
add_custom_target(hvr_git_version
  COMMAND ${CMAKE_COMMAND} -DSRC=${PROJECT_SOURCE_DIR} -DOUT=${CMAKE_CURRENT_BINARY_DIR}/generated/hvr_git_version.h
          -P ${PROJECT_SOURCE_DIR}/cmake/git_version.cmake
  BYPRODUCTS ${CMAKE_CURRENT_BINARY_DIR}/generated/hvr_git_version.h)
add_dependencies(hvr_base hvr_git_version)
target_include_directories(hvr_base PRIVATE ${CMAKE_CURRENT_BINARY_DIR}/generated)
set_source_files_properties(version.cpp PROPERTIES COMPILE_DEFINITIONS "HVR_VERSION=\"${PROJECT_VERSION}\""
                            OBJECT_DEPENDS ${CMAKE_CURRENT_BINARY_DIR}/generated/hvr_git_version.h)
# The shipped assets of this source tree (the default avatar, hands and poses).
set_source_files_properties(default_assets.cpp PROPERTIES COMPILE_DEFINITIONS HVR_SOURCE_ASSETS_DIR="${PROJECT_SOURCE_DIR}/assets")
