// tinygltf (Debian libtinygltf-dev) as hvr uses it: no image decoding or writing (hand models and meshes
// carry no textures), no external files, the C++14 code path. One configuration for every file that
// includes it; core/formats/tinygltf.cpp compiles the implementation.
#pragma once
#define TINYGLTF_NO_STB_IMAGE
#define TINYGLTF_NO_STB_IMAGE_WRITE
#define TINYGLTF_NO_EXTERNAL_IMAGE
#define TINYGLTF_USE_CPP14
#include <tiny_gltf.h>
