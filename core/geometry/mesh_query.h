// Queries on a triangle mesh: vertex normals, part labels, inside tests and ambient occlusion
// (Embree rays), and the two ray helpers the mesh preview shares.
#pragma once
#include <embree3/rtcore.h>

#include <cstdint>
#include <vector>

#include "core/base/types.h"

namespace hvr {

// Area-weighted vertex normals of a triangle mesh.
MatX3f vertexNormals(const MatX3f& vertices, const MatX3i& faces);
// Inside/outside of a closed mesh at n points (xyz interleaved): ray parity along three fixed
// oblique directions, majority vote (robust to rays grazing an edge). 1 = inside.
std::vector<uint8_t> insideMesh(const MatX3f& vertices, const MatX3i& faces, const float* points,
                                size_t n);
// Ambient occlusion per vertex: the unoccluded fraction of `samples` cosine-weighted rays of length
// `distance` (metres), seeded by (seed, vertex); deterministic.
std::vector<float> vertexAmbientOcclusion(const MatX3f& vertices, const MatX3i& faces, int samples,
                                          float distance, uint64_t seed);
// Argmax of each skinning-weight row (the part label of every vertex).
std::vector<uint8_t> argmaxBones(const MatXf& weights);
// Cosine-weighted direction about the unit normal n from two uniform numbers in [0, 1).
Vec3f cosineDirection(const Vec3f& n, float r1, float r2);
// Whether anything of `scene` lies on o + t d for t in (0, tfar).
bool occluded(RTCScene scene, RTCIntersectContext* ctx, const Vec3f& o, const Vec3f& d, float tfar);

}  // namespace hvr
