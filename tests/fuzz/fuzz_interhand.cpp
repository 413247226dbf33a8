// libFuzzer target: InterHand2.6M annotations as a batch job reads them (input format:
// interhand_input.h).
#include <cstddef>
#include <cstdint>
#include <string>

#include "core/base/error.h"
#include "tests/fuzz/interhand_input.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    for (const auto& f :
         hvr::test::interHandFuzzFrames(std::string(reinterpret_cast<const char*>(data), size)))
      if (!f.params.cam.K.allFinite() || !f.params.Th.allFinite())
        __builtin_trap();  // promised finite
  } catch (const hvr::Error&) {}
  return 0;
}
