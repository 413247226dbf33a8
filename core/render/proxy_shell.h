// The sealed posed MANO-HD proxy inflated by an avatar's calibrated shell margins, in an Embree
// scene: per camera ray the intervals inside the inflated shell (fast sampling evaluates only the
// grid samples in them), and hvr calibrate, which measures the margins from the avatar's own
// occupancy field.
#pragma once
#include <functional>
#include <memory>
#include <vector>

#include "core/avatar/avatar.h"
#include "core/render/frame_state.h"

namespace hvr {

class EmbreeMesh;

// Area-weighted vertex normals of a closed triangle mesh, oriented outward (signed volume > 0);
// *orientation = -1 when the faces wind inward, else +1.
MatX3f outwardVertexNormals(const MatX3f& V, const MatX3i& F, float* orientation = nullptr);

class ProxyShell {
 public:
  static constexpr int kMaxIntervals = 6;
  // Inflates fs.posed (network frame) by m.perVertex[v] along the outward vertex normals.
  ProxyShell(const FrameState& fs, const ShellMargins& m);
  ~ProxyShell();
  ProxyShell(const ProxyShell&) = delete;
  ProxyShell& operator=(const ProxyShell&) = delete;
  // Intervals [t0, t1] (ascending, disjoint) where o + t d (network frame) is inside the inflated
  // shell, clipped to [tmin, tmax]. Returns their count (0 = the ray misses the shell). When the
  // hits do not pair up (grazing or self-intersecting shell), one interval from the first to the
  // last hit.
  int intervals(const Vec3f& o, const Vec3f& d, float tmin, float tmax, float* t0, float* t1) const;
  const EmbreeMesh& mesh() const { return *mesh_; }

 private:
  // from the avatar's refittable pool when the state has one
  std::shared_ptr<const EmbreeMesh> mesh_;
  MatX3f faceN_;  // outward normals of the inflated faces (unnormalised)
};

// This pose's sealed proxy scene and its shell for margins m, from fs.scenes (built there on first
// use).
std::shared_ptr<const EmbreeMesh> sealedProxyScene(const FrameState& fs);
std::shared_ptr<const ProxyShell> proxyShellScene(const FrameState& fs, const ShellMargins& m);
// Fast sampling's coarse-phase guard: the sealed proxy inflated by kCoarseGuard everywhere (a
// coarse ray evaluates every grid sample within one spacing of it; from fs.scenes, built there on
// first use). 1 mm: on the 16k-step default avatar's held-out poses a ray grazing a finger lost up
// to 0.12 alpha against dense marching with the bare proxy, 3e-4 with 1 mm, at the same samples.
constexpr float kCoarseGuard = 0.01f;  // network units (dm)
std::shared_ptr<const ProxyShell> coarseGuardScene(const FrameState& fs);

struct CalibrateOptions {
  int poses = 24;            // rest pose, the pose prior's 8 key poses, then samples of the prior
  int probesPerPose = 3000;  // probed vertices per pose (hashed; a different subset per pose)
  uint64_t seed = 1;
  std::function<void(int done, int total)> progress;
};

// Measures per-vertex shell margins: for each pose, a hashed subset of the proxy vertices probed
// outward along the vertex normal at 17 distances (0.5 mm .. 5 cm) and inward at 1 mm steps;
// outward points whose nearest proxy vertex lies in another bone region or on its inner side are
// skipped (they belong to another part of the hand). A probed vertex's margin is the probe distance
// after the largest one where the occupancy exceeded 1e-3 (max over poses); margins are dilated
// over two rings of mesh neighbours, vertices never reached take their region's maximum, and
// everything is x 1.25.
ShellMargins calibrateShell(const Avatar& a, const CalibrateOptions& opt);

// The 8 key poses of tools/hvrtools/pose_prior.py (flat-hand relative, 45 each).
std::vector<std::array<float, 45>> priorKeyPoses();

}  // namespace hvr
