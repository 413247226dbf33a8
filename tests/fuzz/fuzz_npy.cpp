// libFuzzer target: the .npy reader (header dict, dtype, shape, Fortran order, sizes).
#include <cstddef>
#include <cstdint>

#include "core/base/error.h"
#include "core/formats/npy.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    hvr::Tensor t = hvr::parseNpy(data, size, "fuzz");
    if (t.numel() < (1 << 20)) t.toFloat();
  } catch (const hvr::Error&) {}
  return 0;
}
