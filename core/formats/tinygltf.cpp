// tinygltf's implementation, compiled once for the glTF reader (core/import) and writer
// (core/render's mesh export).
#define TINYGLTF_IMPLEMENTATION
#include "core/formats/tinygltf.h"
