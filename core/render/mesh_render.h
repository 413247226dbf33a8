// Mesh preview: pose the mesh, trace primary rays with Embree (packets of 8), shade Lambert (light
// at the camera) x ambient occlusion. Layers: R,G,B,A, Z (camera depth, m), N.X/Y/Z (camera-space
// normal), bone (argmax skinning bone of the hit, 255 = background).
#pragma once
#include <string>
#include <vector>

#include "core/geometry/camera.h"
#include "core/geometry/mesh_query.h"
#include "core/image/image_io.h"

namespace hvr {

struct MeshRenderOptions {
  int aoSamples = 16;
  float aoDistance = 0.03f;  // metres
  Vec3f albedo = Vec3f(0.80f, 0.62f, 0.52f);
  Vec3f background = Vec3f::Zero();
  uint64_t seed = 0;
  // Synthetic-data mode (hvr synth): per-vertex albedo and ambient occlusion, interpolated at the
  // hit. Shading = AO x (ambient + (1 - ambient) x direct), direct = the Lambert of a light at the
  // camera, or with a key light (1 - keyWeight) x that + keyWeight x its Lambert x its visibility
  // (an Embree shadow ray from the hit: cast shadows). Adds the layers albedo.R/G/B and shading.Y,
  // and R,G,B = albedo x shading; with a key light also shadow.Y (1 where a surface facing the key
  // light does not see it) and shading_lit.Y (the shading with every shadow ray unblocked).
  const MatX3f* vertexAlbedo = nullptr;
  const std::vector<float>* vertexAO = nullptr;
  float ambient = 0.2f;
  const Vec3f* keyLight = nullptr;  // unit direction towards a distant light, in the mesh's frame
  float keyWeight = 0.6f;
  // Counterfactual shadings (with a key light): per group, the shading with the key light's shadow
  // rays passing through the group's faces (a face belongs to the bone of most of its vertices,
  // vertexBone), i.e. what a shadow edit of those bones should show (handavatar-reference.md 5).
  // One layer shading_without_<name>.Y per group.
  struct UnshadowGroup {
    std::string name;
    std::vector<int> bones;
  };
  std::vector<UnshadowGroup> unshadowGroups;
};

constexpr uint32_t kNoBone = 255;

Image renderMesh(const MatX3f& vertices, const MatX3i& faces,
                 const std::vector<uint8_t>& vertexBone, const Camera& cam,
                 const MeshRenderOptions& opt = {});

}  // namespace hvr
