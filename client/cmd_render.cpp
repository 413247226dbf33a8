// hvr render: one frame locally (neural avatar or the mesh preview), or on hvr-server with
// --server.
#include <tbb/global_control.h>
#include <unistd.h>

#include <cstdio>
#include <optional>

#include "client/commands.h"
#include "client/progress.h"
#include "core/avatar/avatar.h"
#include "core/base/default_assets.h"
#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/geometry/camera.h"
#include "core/hand/hand_model.h"
#include "core/hand/mano_hd.h"
#include "core/hand/pose.h"
#include "core/image/image_io.h"
#include "core/render/frame_state.h"
#include "core/render/mesh_render.h"
#include "core/render/neural_render.h"

namespace hvr::client {
namespace {

using Clock = std::chrono::steady_clock;

// The EXR (atomic) and the optional PNG preview of a local render.
void writeOutputs(const RenderArgs& a, const hvr::Image& img) {
  hvr::ExrCompression comp;
  if (!hvr::parseCompression(a.compression, &comp))
    hvr::fail("--compression is '", a.compression, "', expected none, zip, piz or dwaa");
  ensureParent(a.out);
  hvr::writeExr(a.out, img, comp);
  if (!a.png.empty()) {
    ensureParent(a.png);
    hvr::writePng(a.png, img);
  }
}

int runMeshRender(const RenderArgs& a) {
  using namespace hvr;
  auto t0 = Clock::now();
  HandPose pose = a.pose.empty() ? HandPose{} : HandPose::load(a.pose);
  if (pose.hand.empty() && pose.pca.empty()) pose.hand.assign(45, 0.f);
  // Without --hand the shipped default hand of the pose's side.
  HandModel base =
      HandModel::load(!a.hand.empty() ? a.hand
                                      : defaultAsset(pose.side == Side::Left ? kDefaultLeftHandRel
                                                                             : kDefaultHandRel));
  HandModel hd = a.hdLevels > 0 ? buildManoHD(base, a.hdLevels) : base;
  bool mirror = false;
  MatX3i faces;
  MatX3f verts = posedHandMesh(hd, pose, &faces, &mirror);
  std::vector<uint8_t> bones = argmaxBones(hd.weights);
  bones.resize(size_t(verts.rows()), 0);  // the seal vertex belongs to the wrist
  Camera cam = a.camera.empty() ? Camera::lookAtPoints(verts, a.size) : Camera::load(a.camera);
  double tPose = msSince(t0);
  auto t1 = Clock::now();
  MeshRenderOptions opt;
  opt.seed = a.seed;
  Image img = renderMesh(verts, faces, bones, cam, opt);
  img.attributes["mode"] = "mesh";
  // (the preview's shaded bone colours, as EXR and PNG conventions read them)
  img.attributes["colour"] = kLinearRec709;
  img.attributes["hand"] = hd.name;
  img.attributes["side"] = sideName(pose.side);
  if (mirror)
    img.attributes["mirrored"] =
        std::string("posed mirrored (the hand model is a ") + sideName(hd.side) + " hand)";
  img.attributes["camera"] = cam.toJson();
  double tRender = msSince(t1);
  writeOutputs(a, img);
  size_t covered = 0;
  for (float v : img.find("A")->data) covered += v > 0;
  std::printf(
      "hvr render: mesh %s (%d vertices, %d faces) %dx%d -> %s%s%s; %zu hand pixels; pose %.1f ms, "
      "trace+shade %.1f ms\n",
      hd.name.c_str(), int(verts.rows()), int(faces.rows()), cam.width, cam.height, a.out.c_str(),
      a.png.empty() ? "" : ", ", a.png.c_str(), covered, tPose, tRender);
  return 0;
}

int runNeuralRender(const RenderArgs& a) {
  using namespace hvr;
  if (a.avatar.empty())
    fail("--mode neural needs --avatar (an *.avatar.safetensors or a reference latest.tar)");
  auto t0 = Clock::now();
  Avatar av = Avatar::load(localAvatarPath(a.avatar));
  const double tLoad = msSince(t0);
  api::ResolvedFrame req = resolveNeural(a, av);
  t0 = Clock::now();
  const auto fs = api::frameStateFor(
      av, req, nullptr);  // (the other hand: built mirrored, flipped back at the end)
  const double tFrame = msSince(t0);
  api::placeCamera(av, *fs, &req);
  // A bar per tile on a terminal (a long render shows it is alive); nothing in logs for one frame.
  std::optional<hvr::client::Progress> bar;
  if (isatty(STDERR_FILENO) == 1)
    req.params.progress = [&](int done, int total) {
      if (!bar) bar.emplace("hvr render: tiles", size_t(total));
      bar->update(size_t(done));
    };
  NeuralFrame fr = api::renderPlaced(av, *fs, req);
  bar.reset();
  Image& img = fr.image;
  writeOutputs(a, img);
  const auto& st = fr.stats;
  std::printf(
      "hvr render: neural %s %dx%d sampling %s -> %s%s%s\n  load %.0f ms, frame state %.0f ms, "
      "render %.0f ms wall (%s%s); "
      "%lld valid rays (%lld interpolated, %lld shaded at their neighbours' geometry), %lld "
      "samples (%lld in a bone box), %lld pair evaluations, %lld shaded\n",
      av.cfg.name.c_str(), req.params.cam.width, req.params.cam.height, a.sampling.c_str(),
      a.out.c_str(), a.png.empty() ? "" : ", ", a.png.c_str(), tLoad, tFrame, st.wallMs,
      st.gemm.c_str(),
      req.params.sampling == Sampling::Fast
          ? (av.cfg.shell.valid ? ", calibrated shell" : ", bone-box intervals: run hvr calibrate")
          : "",
      (long long)st.validRays, (long long)st.interpolatedPixels, (long long)st.geometryShadedPixels,
      (long long)st.samples, (long long)st.inBox, (long long)st.pairEvals, (long long)st.shaded);
  return 0;
}

// No flag of `hvr render` is silently ignored: each given flag applies to the render asked for, or
// the render is refused with the conflict named. The remote encoding follows --out's extension
// unless given.
void checkRenderFlags(const CLI::App& cmd, RenderArgs& ra) {
  auto given = [&](const char* f) { return cmd.count(f) > 0; };
  auto refuse = [&](const std::vector<const char*>& flags, const std::string& why) {
    for (const char* f : flags)
      if (given(f)) hvr::fail(f, " ", why);
  };
  const bool remote = !ra.server.empty();
  const bool neural = isNeural(ra);
  const std::vector<const char*> edits = {"--light-scale", "--albedo-shift", "--albedo-target",
                                          "--albedo-clamp", "--shadow-bones"};
  if (remote) {
    refuse({"--png", "--compression"},
           "does not apply with --server (the server encodes: --encoding png|piz|zip|none|dwaa, or "
           "an --out ending in .png)");
    refuse({"--threads"}, "does not apply with --server (the server's threads render)");
    refuse({"--mode", "--hand", "--hd-levels"},
           "does not apply with --server (servers render neural avatars)");
    refuse({"--reference-input", "--interp-stride", "--pixel-tolerance", "--bone-margin"},
           "does not apply with --server (local renders only)");
    if (!ra.appearance.empty())
      refuse(edits,
             "conflicts with --appearance (the appearance holds the edit; give one or the other)");
    const bool png = ra.out.ends_with(".png");
    if (!given("--encoding"))
      ra.encoding = png ? "png" : "zip";
    else if ((ra.encoding == "png") != png)
      hvr::fail("--encoding ", ra.encoding, " conflicts with --out ", ra.out, " (",
                png ? "a .png name needs --encoding png" : "PNG bytes need an --out ending in .png",
                ")");
  } else {
    refuse({"--appearance", "--encoding", "--layers", "--half", "--deadline"},
           "applies to remote renders only (give --server HOST:PORT)");
  }
  if (!ra.camera.empty()) {
    if (given("--size")) hvr::fail(kSizeWithCamera);
    refuse({"--distance"},
           "applies to automatic framing only (the --camera JSON sets the image size and pose)");
  }
  if (!ra.referenceInput.empty())
    refuse({"--pose", "--camera", "--size", "--distance"},
           "conflicts with --reference-input (it holds the pose and the camera)");
  if (neural) {
    refuse({"--hd-levels"}, "applies to --mode mesh (an avatar carries its own MANO-HD mesh)");
  } else {
    refuse({"--sampling", "--samples", "--interp-stride", "--pixel-tolerance", "--bone-margin",
            "--precision", "--bone-occupancy", "--reference-input"},
           "applies to --mode neural only");
    refuse(edits, "applies to --mode neural only");
  }
  if (ra.sampling != "fast")
    refuse({"--samples", "--interp-stride", "--pixel-tolerance", "--bone-margin"},
           "applies to --sampling fast only");
}

class RenderCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    render = app.add_subcommand("render", "render one frame locally");
    render
        ->add_option(
            "--mode", ra_.mode,
            "neural (default; the avatar) or mesh (MANO-HD preview; default when --hand is given)")
        ->check(CLI::IsMember({"mesh", "neural"}));
    render->add_option("--hand", ra_.hand,
                       "hand model (*.hand.safetensors) for --mode mesh; default: the shipped "
                       "default hand of the pose's side");
    render->add_option("--avatar", ra_.avatar,
                       "avatar (*.avatar.safetensors, a reference latest.tar or a shipped avatar's "
                       "name) for --mode neural; default: the shipped default avatar");
    render->add_option("--sampling", ra_.sampling,
                       "reference (the reference ray box, 64 uniform samples) or fast (calibrated "
                       "proxy shell, coarse-then-refine)");
    render->add_option("--samples", ra_.fastSamples, "samples per ray in fast mode")
        ->check(CLI::Range(2, 1024));
    addFastSamplingOptions(render, &ra_);
    render->add_option("--precision", ra_.precision,
                       "GEMM precision: f32, bf16 or auto (bf16 in fast mode where the CPU has it; "
                       "reference is always f32)");
    render->add_option("--light-scale", ra_.lightScale, "texture edit: illumination x s")
        ->check(CLI::Range(0.f, 100.f));
    render->add_option("--albedo-shift", ra_.albedoShift,
                       "texture edit: RGB delta added to the albedo, e.g. 0.1,0,-0.05");
    render->add_option("--albedo-target", ra_.albedoTarget,
                       "texture edit: target foreground mean albedo, e.g. 0.6,0.45,0.4");
    render->add_flag("--albedo-clamp", ra_.albedoClamp, "clamp the edited albedo to [0, 1]");
    render->add_option("--shadow-bones", ra_.shadowBones,
                       "texture edit: bones whose directed occupancy is set to 0, e.g. 13,14,15");
    render->add_flag("--bone-occupancy", ra_.boneOccupancy, "add layers occ.b00..b15");
    render->add_option("--reference-input", ra_.referenceInput,
                       "network-level inputs in the conformance input.json format");
    render->add_option(
        "--server", ra_.server,
        "render on hvr-server HOST:PORT (--avatar is then the server's avatar name)");
    render->add_option("--appearance", ra_.appearance,
                       "server appearance id (instead of inline edit flags)");
    render->add_option("--encoding", ra_.encoding, "remote output: zip, piz, none, dwaa or png");
    render->add_option("--layers", ra_.layers,
                       "remote output layers: rgba albedo illum depth normal occupancy");
    render->add_flag("--half", ra_.half, "remote output: half-float layers");
    render->add_option("--deadline", ra_.deadline, "remote: seconds before the call is abandoned")
        ->check(CLI::Range(0.1, 86400.0));
    render
        ->add_option("--distance", ra_.distance,
                     "auto framing: hand distance from the camera in metres")
        ->check(CLI::Range(0.05f, 100.f));
    render->add_option("--pose", ra_.pose, "pose JSON (docs/formats.md); default: rest pose");
    render->add_option("--camera", ra_.camera, "camera JSON; default: automatic square framing");
    render->add_option("--size", ra_.size, "image side when framing automatically")
        ->check(CLI::Range(8, hvr::kMaxImageSide));
    render->add_option("--hd-levels", ra_.hdLevels, "MANO-HD subdivision levels")
        ->check(CLI::Range(0, 3));
    render->add_option("--out", ra_.out, "output EXR");
    render->add_option("--png", ra_.png, "optional 8-bit PNG preview");
    render->add_option("--compression", ra_.compression, "EXR compression: zip, piz, none, dwaa");
    render->add_option(
        "--seed", ra_.seed,
        "seed of the part surface samples (neural) or ambient-occlusion rays (mesh)");
    render->add_option("--threads", ra_.threads, "worker threads (0 = all cores)");
  }
  std::vector<CLI::App*> remote() const override { return {render}; }
  std::optional<int> run() override {
    if (!*render) return std::nullopt;
    std::unique_ptr<tbb::global_control> gc;
    if (ra_.threads > 0)
      gc = std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism,
                                                 size_t(ra_.threads));
    checkRenderFlags(*render, ra_);
    if (!ra_.server.empty()) {
      if (ra_.avatar.empty())
        ra_.avatar = soleRemoteAvatar(ra_.server);  // (an error naming them when several)
      return remoteRender(toRemote(ra_));
    }
    // Without --avatar / --hand the shipped default avatar / hand (locally; a server's avatar must
    // be named).
    if (isNeural(ra_)) {
      if (ra_.avatar.empty()) ra_.avatar = defaultAsset(kDefaultAvatarRel);
      return runNeuralRender(ra_);
    }
    if (!ra_.avatar.empty())
      fail(
          "--avatar is for --mode neural; --mode mesh renders --hand (default: the shipped default "
          "hand)");
    return runMeshRender(ra_);  // without --hand: the shipped default hand of the pose's side
  }

 private:
  CLI::App* render = nullptr;
  RenderArgs ra_;
};

}  // namespace

std::unique_ptr<Command> makeRenderCommand() { return std::make_unique<RenderCommand>(); }

}  // namespace hvr::client
