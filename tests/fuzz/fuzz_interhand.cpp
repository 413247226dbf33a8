// libFuzzer target: InterHand2.6M annotations as a batch job reads them. The input is up to four JSON
// documents separated by a line "---" (data, camera, joint_3d, MANO_NeuralAnnot; missing ones are {});
// the frames are built against a synthetic MANO-layout hand (no MANO data in hvr).
#include <cstddef>
#include <cstdint>
#include <string>

#include <nlohmann/json.hpp>

#include "core/error.h"
#include "core/interhand.h"
#include "tests/synthetic.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  static const hvr::HandModel mano = [] {
    hvr::HandModel h = hvr::test::makeSyntheticHand(7);
    h.hands_mean = Eigen::VectorXf::LinSpaced(45, 0.f, 0.2f);
    return h;
  }();
  const std::string text(reinterpret_cast<const char*>(data), size);
  nlohmann::json doc[4] = {nlohmann::json::object(), nlohmann::json::object(), nlohmann::json::object(), nlohmann::json::object()};
  size_t start = 0;
  for (int k = 0; k < 4 && start <= text.size(); ++k) {
    const size_t end = text.find("\n---\n", start);
    const std::string part = text.substr(start, end == std::string::npos ? std::string::npos : end - start);
    doc[k] = nlohmann::json::parse(part, nullptr, false);
    if (doc[k].is_discarded()) return 0;
    if (end == std::string::npos) break;
    start = end + 5;
  }
  hvr::InterHandOptions o;
  o.size = 64;
  try {
    for (const auto& f : hvr::interHandFrames(o, mano, doc[0], doc[1], doc[2], doc[3], "fuzz")) {
      if (!f.params.cam.K.allFinite() || !f.params.Th.allFinite()) __builtin_trap();  // promised finite
    }
  } catch (const hvr::Error&) {
  }
  return 0;
}
