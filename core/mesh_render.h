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
  // Synthetic-data mode (hvr synth): per-vertex albedo and ambient occlusion, interpolated at the hit.
  // Shading = AO x (ambient + (1 - ambient) x direct), direct = the Lambert of a light at the camera, or
  // with a key light (1 - keyWeight) x that + keyWeight x its Lambert x its visibility (an Embree shadow
  // ray from the hit: cast shadows). Adds the layers albedo.R/G/B and shading.Y, and R,G,B = albedo x
  // shading; with a key light also shadow.Y (1 where a surface facing the key light does not see it) and
  // shading_lit.Y (the shading with every shadow ray unblocked).
  const MatX3f* vertexAlbedo = nullptr;
  const std::vector<float>* vertexAO = nullptr;
  float ambient = 0.2f;
  const Vec3f* keyLight = nullptr;  // unit direction towards a distant light, in the mesh's frame
  float keyWeight = 0.6f;
};

// Area-weighted vertex normals of a triangle mesh.
MatX3f vertexNormals(const MatX3f& vertices, const MatX3i& faces);
// Inside/outside of a closed mesh at n points (xyz interleaved): ray parity along three fixed oblique
// directions, majority vote (robust to rays grazing an edge). 1 = inside.
std::vector<uint8_t> insideMesh(const MatX3f& vertices, const MatX3i& faces, const float* points, size_t n);
// Ambient occlusion per vertex: the unoccluded fraction of `samples` cosine-weighted rays of length
// `distance` (metres), seeded by (seed, vertex); deterministic.
std::vector<float> vertexAmbientOcclusion(const MatX3f& vertices, const MatX3i& faces, int samples, float distance, uint64_t seed);

constexpr uint32_t kNoBone = 255;

Image renderMesh(const MatX3f& vertices, const MatX3i& faces, const std::vector<uint8_t>& vertexBone,
                 const Camera& cam, const MeshRenderOptions& opt = {});

// Argmax of each skinning-weight row (the part label of every vertex).
std::vector<uint8_t> argmaxBones(const MatXf& weights);

// worldToCamera / worldToNDC attributes for an image rendered with `cam`.
void setCameraAttributes(const Camera& cam, Image* img);

}  // namespace hvr
