// libFuzzer target: images read by hvr eval / prepare: EXR through OpenEXR, PNG/JPEG through
// libpng / TurboJPEG, then hvr's own size and channel checks.
#include <cstddef>
#include <cstdint>

#include "core/base/error.h"
#include "core/image/image_io.h"
#include "tests/fuzz/fuzz_util.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const bool exr =
      size >= 4 && data[0] == 0x76 && data[1] == 0x2f && data[2] == 0x31 && data[3] == 0x01;
  const std::string path = hvr::fuzz::inputFile(data, size, exr ? ".exr" : ".png");
  try {
    if (exr)
      hvr::readExr(path);
    else
      hvr::readImage8(path, 1024);
  } catch (
      const std::exception&) {  // OpenEXR throws its own exception types (std::exception based)
  }
  return 0;
}
