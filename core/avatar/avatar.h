// A HandAvatar avatar (*.avatar.safetensors): the reference checkpoint's tensors under the
// reference state_dict names (weight normalisation folded) plus metadata holding every
// hyper-parameter of the forward pass. Shapes are read from the file and validated against the
// architecture.
#pragma once
#include <array>
#include <string>
#include <vector>

#include "core/base/tensor.h"
#include "core/geometry/scene_slot.h"
#include "core/hand/hand_model.h"
#include "kernels/pairof.h"
#include "kernels/shading.h"

namespace hvr {

// Calibrated shell around the posed MANO-HD proxy (written by hvr calibrate: tensor
// "hvr.shell_outside_dm" and metadata "shell_margins"): fast sampling evaluates only grid samples
// inside the sealed proxy inflated per vertex by perVertex[v] along the vertex normal. Absent =
// bone-box intervals.
struct ShellMargins {
  bool valid = false;
  std::vector<float> perVertex;  // (V+1) dm, sealed-proxy vertices (seal vertex last)
  std::array<float, 17>
      outside{};     // dm: per region (dominant bone 0..15, 16 = wrist cap) the largest perVertex
  float inside = 0;  // dm: depth inside where transmittance fell below 1e-4 (1 mm steps)
  float opaqueFraction = 0;  // fraction of probed vertices where it did before leaving the proxy
  std::string how;           // how they were found (poses, points, thresholds)
  // fast sampling's dense-phase interpolation stride (calibrateInterpolation)
  int interpStride = 1;
  // fast sampling's image-space interpolation tolerance (the same; 0 = off)
  float pixelTolerance = 0;
  float boneMargin = 0;  // dm: fast sampling's bone margin (kern::pairofBatch; the same; 0 = off)
  // Whether fast sampling in bf16 holds the quality gate on this avatar (the same: -1 not measured,
  // e.g. calibrated on a CPU without native bf16; 0 it does not, 1 it does). `--precision auto`
  // runs bf16 unless this is 0.
  int fastBf16 = -1;
};

// Largest value per region (0..15 dominant bone, 16 wrist cap) of a per-vertex array.
std::array<float, 17> shellRegionMaxima(const std::vector<float>& perVertex,
                                        const std::vector<uint8_t>& region);

struct AvatarConfig {
  std::string name = "avatar";
  Side side = Side::Right;
  float sigma = 0.05f;                // masked soft-max temperature
  float softBeta = 0.05f;             // soft occupancy slope
  float bboxPadding = 2.0f;           // bone box size multiplier
  float scale = 10.f;                 // metres -> network units (dm)
  float poseOffset = 0.01f;           // added to the 45 hand-pose components
  int centerJoint = 4;                // posed joint the network frame is centred on
  int knn = 4;                        // anchor neighbours
  int nTight = 128, nExtended = 128;  // part surface samples
  int nRaySamples = 64;               // reference samples per ray
  float rayBoxOffset = 0.01f;         // loader padding of the ray box (dm)
  float rayBoxTestPad = 0.01f;        // extra padding of the ray-box test (dm)
  std::vector<int> sealLoop;          // wrist loop of the HD mesh (from the topology when absent)
  std::array<int, 5> distal = {333, 444, 672, 555,
                               744};  // joints 16..20: index, middle, pinky, ring, thumb tips
  ShellMargins shell;  // fast-sampling shell (hvr calibrate); invalid = bone-box intervals
};

struct Avatar {
  AvatarConfig cfg;
  HandModel hd;  // MANO-HD: v_template, faces, lbs_weights, J_regressor, posedirs, parents
  Vec3f transl = Vec3f::Zero();
  kern::RowMat vertDict;  // (V x 39) PE of template vertices
  std::array<kern::Dense, 5> deformer;
  // M_shape's first layer on the vertex encodings alone (V x 128: vertDict times lin0's first
  // rows, in blocks of kDeformBlock vertices), pose-independent; buildFrame adds the pose's bias.
  kern::RowMat deformBase;
  static constexpr int kDeformBlock = 1024;
  std::array<std::vector<std::array<int32_t, 3>>, 16> tightFaces, extendedFaces;
  std::array<std::vector<int32_t>, 16> tightVerts;
  std::vector<std::array<int32_t, 3>> anchorFaces;
  std::vector<std::array<float, 3>> anchorBary;
  kern::PairOFNet pairof;
  kern::SelfNet self;
  TensorFile source;  // the tensors as loaded (folded), for writing back

  std::vector<uint8_t> shellRegion;  // per sealed-proxy vertex (V+1): dominant bone, 16 = wrist cap
  // shared by copies (same topology)
  std::shared_ptr<ProxySceneSlot> proxyScenes = newProxySceneSlot();

  int numVertices() const { return hd.numVertices(); }
  // Stores calibrated shell margins in the config and the metadata written by save().
  void setShell(const ShellMargins& m);

  // From reference-named tensors (weight_g/weight_v pairs are folded) and hvr metadata.
  static Avatar fromTensorFile(TensorFile f, const std::string& what = "avatar");
  // *.avatar.safetensors, or a reference `latest.tar` (its `network` state_dict, default metadata).
  static Avatar load(const std::string& path);
  void save(const std::string& path) const;
};

// NAME for ".../NAME.avatar.safetensors" (an avatar's one name: hvr-server serves it as NAME, hvr
// render and the EXR headers call it NAME); "" for other paths.
std::string avatarNameFromPath(const std::string& path);

// Folds every `<layer>.weight_g` / `<layer>.weight_v` pair into `<layer>.weight` (W = g V /
// |V|_row).
void foldWeightNorm(TensorFile* f);
// Writes the default metadata (reference test_cap0 configuration) for keys not yet present.
void fillDefaultAvatarMetadata(TensorFile* f);

}  // namespace hvr
