// Mesh preview: pose the mesh, trace primary rays with Embree (packets of 8), shade Lambert (light at
// the camera) x ambient occlusion. Layers: R,G,B,A, Z (camera depth, m), N.X/Y/Z (camera-space
// normal), bone (argmax skinning bone of the hit, 255 = background).
#pragma once
#include "core/camera.h"
#include "core/image_io.h"

namespace hvr {

struct MeshRenderOptions {
  int aoSamples = 16;
  float aoDistance = 0.03f;   // metres
  Vec3f albedo = Vec3f(0.80f, 0.62f, 0.52f);
  Vec3f background = Vec3f::Zero();
  uint64_t seed = 0;
};

constexpr uint32_t kNoBone = 255;

Image renderMesh(const MatX3f& vertices, const MatX3i& faces, const std::vector<uint8_t>& vertexBone,
                 const Camera& cam, const MeshRenderOptions& opt = {});

// Argmax of each skinning-weight row (the part label of every vertex).
std::vector<uint8_t> argmaxBones(const MatXf& weights);

// worldToCamera / worldToNDC attributes for an image rendered with `cam`.
void setCameraAttributes(const Camera& cam, Image* img);

}  // namespace hvr
