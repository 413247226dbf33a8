// hvr mesh: the posed avatar's occupancy surface as a mesh, locally or by ExportMesh on hvr-server.
#include <algorithm>
#include <chrono>
#include <cstdio>

#include "client/commands.h"
#include "core/avatar/avatar.h"
#include "core/base/default_assets.h"
#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/hand/pose.h"
#include "core/render/frame_state.h"
#include "core/render/mesh_export.h"
#include "core/render/neural_render.h"

namespace hvr::client {
namespace {

using Clock = std::chrono::steady_clock;

struct MeshArgs {
  std::string avatar, pose, out, server;
  double deadline = 300;
  int resolution = 128;
  float level = 0.5f;
  bool noColour = false;
  uint64_t seed = 0;
};

// hvr mesh: the posed avatar's occupancy surface as a mesh (docs/rendering.md, "Mesh export").
int runMesh(const MeshArgs& m) {
  using namespace hvr;
  auto t0 = Clock::now();
  meshFormatOf(m.out);  // the output's format before any work
  Avatar av =
      Avatar::load(m.avatar.empty() ? defaultAsset(kDefaultAvatarRel) : localAvatarPath(m.avatar));
  RenderArgs ra;
  ra.pose = m.pose.empty() ? defaultAsset(kDefaultPoseRel) : m.pose;
  ra.seed = m.seed;
  const api::ResolvedFrame req = resolveNeural(ra, av);
  const HandSide hs(av, req.input, req.side);
  const bool mirror = hs.mirror;
  const FrameState fs = buildFrame(av, hs.stateInput());
  MeshExportOptions opt;
  opt.resolution = m.resolution;
  opt.level = m.level;
  opt.colour = !m.noColour;
  ExtractedMesh mesh = avatarMesh(av, fs, opt);
  // The posed proxy (the sealed MANO-HD mesh) in the same frame, for the distance report.
  MatX3f proxy = fs.posed / av.cfg.scale;
  if (mirror) {  // the other hand: the mirrored world's mesh, mirrored back
    mirrorMesh(&mesh);
    proxy.col(0) *= -1.f;
  }
  const HandPose pose = HandPose::load(ra.pose);
  const Vec3f transl = hs.meshTranslation(
      fs, pose.transl, pose.translOrigin);  // the network frame's origin in the world (metres)
  mesh.V.rowwise() += transl.transpose();
  proxy.rowwise() += transl.transpose();
  std::vector<float> d = distancesToMesh(mesh, proxy, fs.sealedFaces);
  double mean = 0;
  for (float v : d) mean += v / double(std::max<size_t>(1, d.size()));
  std::vector<float> sorted = d;
  std::sort(sorted.begin(), sorted.end());
  const float p95 = sorted.empty()
                        ? 0.f
                        : sorted[std::min(sorted.size() - 1, size_t(0.95 * double(sorted.size())))];
  ensureParent(m.out);
  writeMesh(mesh, m.out);
  std::printf(
      "hvr mesh: %s%s -> %s\n  grid %dx%dx%d (voxel %.2f mm, %lld occupancy evaluations), level "
      "%g: %lld vertices, %lld triangles, %s\n"
      "  distance to the posed MANO-HD proxy: mean %.2f mm, 95th percentile %.2f mm, max %.2f mm\n"
      "  occupancy %.0f ms, extraction %.0f ms, colour %.0f ms, total %.0f ms\n",
      av.cfg.name.c_str(), mirror ? " (the other hand: mirrored)" : "", m.out.c_str(), mesh.grid[0],
      mesh.grid[1], mesh.grid[2], 1e3 * mesh.voxel, (long long)mesh.evaluated, double(m.level),
      (long long)mesh.V.rows(), (long long)mesh.F.rows(),
      isClosedManifold(mesh) ? "closed" : "NOT closed", 1e3 * mean, 1e3 * p95,
      sorted.empty() ? 0.0 : 1e3 * sorted.back(), mesh.fieldMs, mesh.extractMs, mesh.colourMs,
      msSince(t0));
  return 0;
}

class MeshCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand("mesh",
                              "the posed avatar's occupancy surface as a mesh (glTF binary, PLY or "
                              "OBJ) with M_albedo vertex colours");
    cmd_->add_option(
            "--avatar", m_.avatar,
            "avatar (a file or a shipped avatar's name); default: the committed default avatar")
        ->default_str(hvr::defaultAsset(hvr::kDefaultAvatarRel));
    cmd_->add_option("--pose", m_.pose,
                     "pose JSON ('side': 'left' mirrors); default: the README demo pose")
        ->default_str(hvr::defaultAsset(hvr::kDefaultPoseRel));
    cmd_->add_option("-o,--out", m_.out, "output mesh: *.glb, *.ply or *.obj")->required();
    cmd_->add_option("--resolution", m_.resolution,
                     "voxels along the longest axis of the bone boxes' bounds")
        ->check(CLI::Range(8, 512))
        ->capture_default_str();
    cmd_->add_option("--level", m_.level, "occupancy iso-level")
        ->check(CLI::Range(0.01f, 0.99f))
        ->capture_default_str();
    cmd_->add_flag("--no-colour", m_.noColour, "no per-vertex M_albedo colours");
    cmd_->add_option("--seed", m_.seed, "part sample seed")->capture_default_str();
    cmd_->add_option("--server", m_.server,
                     "HOST:PORT of hvr-server: ExportMesh there (--avatar is then a served name)");
    cmd_->add_option("--deadline", m_.deadline, "remote: seconds")
        ->check(CLI::Range(1.0, 86400.0))
        ->capture_default_str();
  }
  std::vector<CLI::App*> remote() const override { return {cmd_}; }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    if (!m_.server.empty()) {
      RemoteMesh rm;
      rm.server = m_.server;
      rm.avatar = m_.avatar.empty() ? "default_right" : m_.avatar;
      rm.pose = m_.pose.empty() ? hvr::defaultAsset(hvr::kDefaultPoseRel) : m_.pose;
      rm.out = m_.out;
      rm.resolution = m_.resolution;
      rm.level = m_.level;
      rm.noColour = m_.noColour;
      rm.seed = m_.seed;
      rm.deadline = m_.deadline;
      return remoteMesh(rm);
    }
    return runMesh(m_);
  }

 private:
  CLI::App* cmd_ = nullptr;
  MeshArgs m_;
};

}  // namespace

std::unique_ptr<Command> makeMeshCommand() { return std::make_unique<MeshCommand>(); }

}  // namespace hvr::client
