// libFuzzer target: the glTF / GLB hand importer (tinygltf parsing, then hvr's checks of the skin,
// joints, weights and mesh).
#include <cstddef>
#include <cstdint>

#include "core/base/error.h"
#include "core/import/gltf_import.h"
#include "tests/fuzz/fuzz_util.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const bool text = size > 0 && data[0] == '{';
  const std::string path = hvr::fuzz::inputFile(data, size, text ? ".gltf" : ".glb");
  try {
    hvr::importGltfHand(path);
  } catch (const hvr::Error&) {
  } catch (const std::exception&) {  // tinygltf/nlohmann failures surface as std exceptions in the
                                     // importer
  }
  return 0;
}
