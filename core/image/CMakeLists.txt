add_library(hvr_image STATIC image_io.cpp metrics.cpp)
target_link_libraries(hvr_image PUBLIC hvr_geometry PRIVATE OpenEXR::OpenEXR Imath::Imath PNG::PNG ${TURBOJPEG_LIBRARY})
target_include_directories(hvr_image PRIVATE ${TURBOJPEG_INCLUDE_DIR})
