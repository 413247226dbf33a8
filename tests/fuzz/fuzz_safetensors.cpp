// libFuzzer target: the safetensors reader (offsets, shapes, dtypes, metadata, the digest) and, for
// files that parse, the avatar and hand-model loaders on top of it.
#include <cstddef>
#include <cstdint>

#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/formats/safetensors.h"
#include "core/hand/hand_model.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    hvr::TensorFile f = hvr::parseSafetensors(data, size, "fuzz");
    const std::string fmt = f.meta("format");
    try {
      if (fmt.rfind("hvr.avatar", 0) == 0)
        hvr::Avatar::fromTensorFile(f, "fuzz");
      else
        hvr::HandModel::fromTensorFile(f, "fuzz");
    } catch (const hvr::Error&) {}
    auto again = hvr::serializeSafetensors(f);  // what parsed must serialise and parse back
    hvr::parseSafetensors(again.data(), again.size(), "fuzz-again");
  } catch (const hvr::Error&) {}
  return 0;
}
