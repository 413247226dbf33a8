// safetensors reader and writer (our own): 8-byte little-endian header length, a JSON header with
// dtype / shape / data_offsets per tensor and a `__metadata__` string map, then the raw data.
// Every offset and size is checked before any data is touched.
#pragma once
#include <string>

#include "core/base/tensor.h"

namespace hvr {

// Metadata key of the integrity digest hvr writes into every safetensors file: "sha256:<64 hex>"
// over the metadata (all other keys) and every tensor's name, dtype, shape and bytes
// (docs/formats.md).
constexpr const char* kDigestKey = "hvr.digest";
std::string tensorFileDigest(const TensorFile& file);

// Reading checks the digest when the file has one (a mismatch names both values) and sets
// digestVerified.
TensorFile readSafetensors(const std::string& path);
TensorFile parseSafetensors(const uint8_t* bytes, size_t size,
                            const std::string& name = "<memory>");
std::vector<uint8_t> serializeSafetensors(const TensorFile& file);
void writeSafetensors(const std::string& path,
                      const TensorFile& file);  // atomic; records the digest

}  // namespace hvr
