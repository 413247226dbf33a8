// The InterHand fuzz input format, shared by the fuzzer and the regression replay: up to four JSON
// documents separated by a line "---" (data, camera, joint_3d, MANO_NeuralAnnot; missing ones are
// {}), built into frames against a synthetic MANO-layout hand (no MANO data in hvr).
#pragma once

#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "core/data/interhand.h"
#include "tests/common/synthetic.h"

namespace hvr::test {

// The frames of one fuzz input; an empty list when a document is not JSON. Throws what
// interHandFrames throws.
inline std::vector<InterHandFrame> interHandFuzzFrames(const std::string& text) {
  static const HandModel mano = [] {
    HandModel h = makeSyntheticHand(7);
    h.hands_mean = Eigen::VectorXf::LinSpaced(45, 0.f, 0.2f);
    return h;
  }();
  nlohmann::json doc[4] = {nlohmann::json::object(), nlohmann::json::object(),
                           nlohmann::json::object(), nlohmann::json::object()};
  size_t start = 0;
  for (int k = 0; k < 4 && start <= text.size(); ++k) {
    const size_t end = text.find("\n---\n", start);
    doc[k] = nlohmann::json::parse(
        text.substr(start, end == std::string::npos ? std::string::npos : end - start), nullptr,
        false);
    if (doc[k].is_discarded()) return {};
    if (end == std::string::npos) break;
    start = end + 5;
  }
  InterHandOptions o;
  o.size = 64;
  return interHandFrames(o, mano, doc[0], doc[1], doc[2], doc[3], "fuzz");
}

}  // namespace hvr::test
