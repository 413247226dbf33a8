// safetensors reader and writer (our own): 8-byte little-endian header length, a JSON header with
// dtype / shape / data_offsets per tensor and a `__metadata__` string map, then the raw data.
// Every offset and size is checked before any data is touched.
#pragma once
#include <string>

#include "core/tensor.h"

namespace hvr {

TensorFile readSafetensors(const std::string& path);
TensorFile parseSafetensors(const uint8_t* bytes, size_t size, const std::string& name = "<memory>");
std::vector<uint8_t> serializeSafetensors(const TensorFile& file);
void writeSafetensors(const std::string& path, const TensorFile& file);  // atomic

}  // namespace hvr
