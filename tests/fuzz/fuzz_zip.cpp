// libFuzzer target: the zip reader and the PyTorch checkpoint loader on top of it.
#include <cstddef>
#include <cstdint>

#include "core/base/error.h"
#include "core/formats/torch_checkpoint.h"
#include "core/formats/zip_reader.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    hvr::ZipReader z(std::vector<uint8_t>(data, data + size), "fuzz", uint64_t(64) << 20);
    for (auto& e : z.entries()) {
      try {
        z.read(e);
      } catch (const hvr::Error&) {}
    }
  } catch (const hvr::Error&) {}
  try {
    hvr::loadTorchCheckpointBytes(std::vector<uint8_t>(data, data + size), "fuzz");
  } catch (const hvr::Error&) {}
  return 0;
}
