// Per-pose state of a neural frame (computed once per pose, reused by every ray): the reference
// pose conventions, M_shape offsets, MANO-HD LBS in the network frame, the seal, bone transforms
// and padded boxes, seeded per-part surface samples -> Q_part codes, posed anchors and their exact
// 4-NN grid.
#pragma once
#include <array>
#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

#include "core/avatar/avatar.h"
#include "kernels/gemm.h"
#include "kernels/knn.h"
#include "kernels/pairof.h"
#include "kernels/shading.h"

namespace hvr {

struct FrameInput {
  // flat-hand relative joints 1..15
  Eigen::Matrix<float, 45, 1> pose45 = Eigen::Matrix<float, 45, 1>::Zero();
  // pose45 already includes the avatar's +pose_offset (exact network input)
  bool poseHasOffset = false;
  Vec3f root = Vec3f::Zero();  // camera-relative root axis-angle
  uint64_t seed = 0;           // part surface samples come from (seed, part, index)
  // Injected part-encoder input (16 parts x (n_tight + n_extended) x 6: bone-frame xyz, normal).
  const std::array<kern::RowMat, 16>* partSamples = nullptr;
  // The precision of the Q_part codes: BF16 for fast renders in bf16 (frameStateFor follows the
  // render's resolved precision), F32 otherwise. The posed mesh is f32 either way. Part of the
  // frame cache's key.
  kern::Precision precision = kern::Precision::F32;
};

struct FrameTimings {
  double deformMs = 0, lbsMs = 0, encodeMs = 0, anchorsMs = 0;
  double deformMacs = 0, encodeMacs = 0;
};

class EmbreeMesh;
class ProxyShell;
class RefitScenePool;

// Embree scenes over a pose's proxy, built on first use and then shared by every render of the pose
// (other cameras, edits, sampling modes; the server's and batch jobs' FrameCache hands out one
// state per pose): the sealed posed proxy (normals layer), the calibrated shell (fast sampling's
// intervals) and the coarse phase's guard.
struct FrameScenes {
  std::mutex sealedMu, shellMu, guardMu;  // one each: a render builds them at once
  std::shared_ptr<const EmbreeMesh> sealed;
  std::shared_ptr<const ProxyShell> guard;  // fast sampling's coarse-phase guard (coarseGuardScene)
  std::shared_ptr<const ProxyShell> shell;
  std::vector<float> shellMargins;  // what `shell` was inflated by (a state rendered with other
                                    // margins builds its own)
  // the avatar's refittable scenes (both come from it; null: built afresh)
  std::shared_ptr<RefitScenePool> pool;
};

struct FrameState {
  MatX3f shaped;  // (V,3) metres, after M_shape and re-centring
  MatX3f posed;   // (V+1,3) network frame (dm), seal vertex last
  MatX3i sealedFaces;
  // 16 + distal (index, middle, pinky, ring, thumb)
  Eigen::Matrix<float, 21, 3, Eigen::RowMajor> joints;
  // Where the MANO layer's origin (its output's 0, before smplx's transl) lies in the network frame
  // (dm): -scale * posed centre joint + the module translation. A pose whose transl is smplx's
  // (TranslOrigin::Mano) is placed by Th = scale * transl - manoOrigin (HandSide::intoAvatarWorld).
  Vec3f manoOrigin = Vec3f::Zero();
  std::array<float, 48> fullPose{};
  std::array<Mat4f, 16> boneTrans;  // B_k = inverse([G_k | J_k])
  std::array<Vec3f, 16> boxCenter, boxSize;
  std::array<kern::RowMat, 16> partSamples;
  kern::PairOFFrame pairof;
  kern::RowMat anchors;  // (A,3) posed anchors
  kern::AnchorGrid grid;
  kern::SelfFrame self;
  FrameTimings timings;
  FrameInput input;  // what it was built from (partSamples cleared: `injected` says whether there
                     // were any)
  bool injected = false;
  // shared by copies of this state
  std::shared_ptr<FrameScenes> scenes = std::make_shared<FrameScenes>();
};

FrameState buildFrame(const Avatar& a, const FrameInput& in);

// Deterministic counter-based random numbers: (seed, stream, index) -> uniform [0,1).
double hashUniform(uint64_t seed, uint64_t stream, uint64_t index);

}  // namespace hvr
