// libFuzzer target: the restricted pickle reader (torch storages resolved to zero bytes, MANO
// globals on).
#include <cstddef>
#include <cstdint>

#include "core/base/error.h"
#include "core/formats/pickle.h"
#include "core/import/mano_import.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  hvr::PickleOptions opt;
  opt.maxMemo = 1 << 16;
  opt.maxStack = 1 << 16;
  opt.extraGlobals = {"numpy.core.multiarray._reconstruct",
                      "numpy.ndarray",
                      "numpy.dtype",
                      "chumpy.ch.Ch",
                      "chumpy.reordering.Select",
                      "scipy.sparse._csc.csc_matrix",
                      "_codecs.encode"};
  opt.loadStorage = [](const std::string&, hvr::DType d, int64_t n) {
    if (n > (1 << 20)) throw hvr::Error("storage too large for the fuzzer");
    return std::vector<uint8_t>(size_t(n) * hvr::dtypeSize(d), 0);
  };
  try {
    hvr::PyRef r = hvr::loadPickle(data, size, opt, "fuzz");
    if (r && r->kind == hvr::PyObj::Dict)
      for (size_t i = 1; i < r->items.size(); i += 2) {
        try {
          hvr::pyToTensor(r->items[i], "fuzz");
        } catch (const hvr::Error&) {}
      }
  } catch (const hvr::Error&) {}
  return 0;
}
