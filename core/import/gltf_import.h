// `hvr import gltf`: a skinned glTF/GLB hand with WebXR joint names -> a hand model in MANO layout.
#pragma once
#include <string>

#include "core/hand/hand_model.h"

namespace hvr {

struct GltfImportOptions {
  int regressorNeighbours = 16;  // vertices around each joint used by the derived joint regressor
  std::string name, license;
};

// Reads a skinned glTF hand (25 WebXR joints), welds vertices split by UV seams, maps the skin onto
// the 16-joint MANO chain, derives a joint regressor and adds the synthetic shape space of
// docs/formats.md ("Default hand shape space").
HandModel importGltfHand(const std::string& path, const GltfImportOptions& opt = {});

// The synthetic shape space (10 components, 0.1 relative change per unit) for any MANO-layout
// model.
MatXf syntheticShapeSpace(const MatX3f& vtemplate, const MatXf& weights, const MatX3f& joints,
                          const std::array<int, 5>& tipIds);

}  // namespace hvr
