// Mesh export: the level set of an avatar's PairOF occupancy for one pose, extracted from a regular
// grid with OpenVDB's volume-to-mesh, coloured by M_albedo at the vertices, written as glTF binary,
// PLY or OBJ.
#pragma once
#include <Eigen/Core>
#include <functional>
#include <string>
#include <vector>

#include "core/avatar/avatar.h"
#include "core/hand/hand_model.h"
#include "core/render/frame_state.h"

namespace hvr {

struct ExtractedMesh {
  MatX3f V;                 // vertices (metres, the avatar's posed frame)
  MatX3i F;                 // triangles, counter-clockwise seen from outside
  MatX3f albedo;            // per vertex, the network's code values (sRGB); may be empty
  int grid[3] = {0, 0, 0};  // grid points per axis
  float voxel = 0;          // grid spacing (metres)
  int64_t evaluated = 0;    // field evaluations
  double fieldMs = 0, extractMs = 0, colourMs = 0;
  // the caller's cancellation stopped the field evaluation (the mesh is empty)
  bool cancelled = false;
};

// A field on points: n points (x, y, z) -> n values.
using FieldFn = std::function<void(const float* xyz, int64_t n, float* value)>;

// The surface {field = level} inside the box [lo, hi] (the field's own units; the box is padded by
// one voxel so a field that is below the level on the box's faces gives a closed surface), sampled
// with `resolution` voxels along the box's longest axis. Inside is where the field exceeds the
// level. Vertices in the field's units. cancelled is polled between grid slices.
ExtractedMesh extractLevelSet(const FieldFn& field, const Eigen::Vector3f& lo,
                              const Eigen::Vector3f& hi, int resolution, float level,
                              const std::function<bool()>& cancelled = {});

struct MeshExportOptions {
  int resolution = 128;             // voxels along the longest axis of the bone boxes' bounds
  float level = 0.5f;               // occupancy iso-level (the reference's level_set)
  bool colour = true;               // per-vertex M_albedo
  std::function<bool()> cancelled;  // polled between grid slices
};

// The posed avatar's occupancy surface (fs from buildFrame): grid over the union of the bone boxes
// (the occupancy is exactly 0 outside them), PairOF through the batched kernels (f32), vertices in
// metres.
ExtractedMesh avatarMesh(const Avatar& a, const FrameState& fs, const MeshExportOptions& opt);

// The other hand: a mesh of the mirrored world mirrored back (x -> -x, the winding flipped).
void mirrorMesh(ExtractedMesh* m);

// Mesh encodings: glTF 2.0 binary (COLOR_0 linear, as glTF specifies), PLY (binary little-endian,
// 8-bit sRGB colours) and OBJ (vertex colours as the common "v x y z r g b" extension, sRGB 0..1).
std::string encodeGlb(const ExtractedMesh& m);
std::string encodePly(const ExtractedMesh& m);
std::string encodeObj(const ExtractedMesh& m);
// The encoding a mesh file name asks for, by its extension (.glb, .ply, .obj, any case); fails
// naming the path otherwise.
enum class MeshFormat { Glb, Ply, Obj };
MeshFormat meshFormatOf(const std::string& path);
// By the extension of path (meshFormatOf), written atomically.
void writeMesh(const ExtractedMesh& m, const std::string& path);

// Closed and consistently oriented: every edge is shared by exactly two triangles, once in each
// direction.
bool isClosedManifold(const ExtractedMesh& m);
// The signed volume the triangles enclose (positive when they turn counter-clockwise seen from
// outside); meaningful for a closed mesh.
double enclosedVolume(const ExtractedMesh& m);
// Distances (same units as the mesh) from each mesh vertex to the nearest point of a triangle mesh.
std::vector<float> distancesToMesh(const ExtractedMesh& m, const MatX3f& V, const MatX3i& F);

}  // namespace hvr
