// What the render-like commands share: the flags as a remote request, and the neural request they
// resolve to.
#include <algorithm>
#include <filesystem>
#include <fstream>

#include <nlohmann/json.hpp>

#include "client/commands.h"
#include "core/avatar/avatar.h"
#include "core/base/default_assets.h"
#include "core/base/error.h"
#include "core/base/json.h"

namespace hvr::client {

bool parseSamplingOk(const std::string& s) { return s == "reference" || s == "fast"; }

bool isNeural(const RenderArgs& ra) {
  return ra.mode == "neural" || (ra.mode.empty() && ra.hand.empty());
}

RemoteRender toRemote(const RenderArgs& a) {
  RemoteRender r;
  r.server = a.server;
  r.avatar = a.avatar;
  r.pose = a.pose;
  r.framing = a.framing;
  r.camera = a.camera;
  r.out = a.out;
  r.sampling = a.sampling;
  r.precision = a.precision;
  r.appearance = a.appearance;
  r.encoding = a.encoding;
  r.size = a.size;
  r.samples = a.fastSamples == 64 ? 0 : a.fastSamples;
  r.distance = a.distance;
  r.lightScale = a.lightScale;
  r.seed = a.seed;
  r.albedoShift = a.albedoShift;
  r.albedoTarget = a.albedoTarget;
  r.shadowBones = a.shadowBones;
  r.albedoClamp = a.albedoClamp;
  r.boneOccupancy = a.boneOccupancy;
  r.half = a.half;
  r.layers = a.layers;
  r.deadline = a.deadline;
  r.pngPreviews = a.pngPreviews;
  return r;
}

// The request of a neural render from the CLI flags: the pose and camera JSON become the hvr.v1
// request `hvr render --server` sends, resolved by the server's own path (proto/request.h), so a
// local render is the server's render by construction; then the local-only A/B knobs.
// --reference-input (the original code's input.json, already in its network units) replaces the
// frame; the options resolve as always.
hvr::api::ResolvedFrame resolveNeural(const RenderArgs& a, const hvr::Avatar& av) {
  using namespace hvr;
  if (!parseSamplingOk(a.sampling))
    fail("--sampling is '", a.sampling, "', expected reference or fast");
  RemoteRender rr = toRemote(a);
  if (!a.referenceInput.empty()) rr.pose.clear(), rr.camera.clear();
  api::ResolvedFrame r = resolveLocal(rr, av);
  NeuralRenderParams& p = r.params;
  p.fastInterpStride = a.interpStride;
  p.fastPixelTolerance = a.pixelTolerance;
  p.fastBoneMargin = a.boneMargin < 0 ? -1.f : a.boneMargin / 100.f;  // mm -> dm
  if (a.referenceInput.empty()) return r;
  const nlohmann::json j = readJsonFile(a.referenceInput, "--reference-input");
  auto vec = [&](const char* k, size_t n) {
    if (!j.contains(k) || !j[k].is_array() || j[k].size() != n)
      fail(a.referenceInput, ": field '", k, "' must be an array of ", n, " numbers");
    return j[k].get<std::vector<float>>();
  };
  auto pv = vec("dst_posevec_float32", 45);
  for (int i = 0; i < 45; ++i) r.input.pose45[i] = pv[size_t(i)];
  r.input.poseHasOffset = true;
  auto root = vec("root_rotation_axis_angle_cam", 3);
  r.input.root = Vec3f(root[0], root[1], root[2]);
  r.side = av.cfg.side;
  r.autoFrame = false;
  r.thIsTransl = false;  // Th places the network origin (the reference's own units)
  p.translOrigin = TranslOrigin::MiddleMcp;
  auto th = vec("Th", 3);
  p.Th = Vec3f(th[0], th[1], th[2]);
  p.cam = NeuralCamera{};
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k) p.cam.K(i, k) = j.at("K").at(size_t(i)).at(size_t(k)).get<float>();
  if (j.contains("R"))
    for (int i = 0; i < 3; ++i)
      for (int k = 0; k < 3; ++k) p.cam.R(i, k) = j["R"][size_t(i)][size_t(k)].get<float>();
  if (j.contains("T")) {
    auto T = vec("T", 3);
    p.cam.T = Vec3f(T[0], T[1], T[2]);
  }
  p.cam.width = j.value("image_width", 256);
  p.cam.height = j.value("image_height", 256);
  auto bmin = vec("ray_box_min", 3), bmax = vec("ray_box_max", 3);
  p.rayBox = std::make_pair(Vec3f(bmin[0], bmin[1], bmin[2]), Vec3f(bmax[0], bmax[1], bmax[2]));
  if (j.contains("bgcolor_0_255")) {
    auto bg = vec("bgcolor_0_255", 3);
    p.background = Vec3f(bg[0], bg[1], bg[2]) / 255.f;
  }
  return r;
}

void addFastSamplingOptions(CLI::App* sub, RenderArgs* a) {
  sub->add_option(
         "--interp-stride", a->interpStride,
         "fast mode: dense-phase interpolation stride (0 = the avatar's calibrated one, 1 = off)")
      ->check(CLI::Range(0, 8));
  sub->add_option("--pixel-tolerance", a->pixelTolerance,
                  "fast mode: image-space interpolation tolerance (-1 = the avatar's calibrated "
                  "one, 0 = off)")
      ->check(CLI::Range(-1.f, 1.f));
  sub->add_option("--bone-margin", a->boneMargin,
                  "fast mode: bone margin in mm (PairOF skips bones whose part is farther; -1 = "
                  "the avatar's calibrated one, 0 = off)")
      ->check(CLI::Range(-1.f, 1000.f));
}

// What a frame looks like and what is written, for streams as for `hvr render`: the texture edit
// (inline or a stored appearance), the layers, half floats, PNG previews (hvr sequence and hvr
// live).
void addStreamOutputOptions(CLI::App* sub, RenderArgs* args) {
  sub->add_option("--appearance", args->appearance,
                  "server appearance id (instead of inline edit flags)");
  sub->add_option("--light-scale", args->lightScale, "texture edit: illumination x s")
      ->check(CLI::Range(0.f, 100.f));
  sub->add_option("--albedo-shift", args->albedoShift,
                  "texture edit: RGB delta added to the albedo, e.g. 0.1,0,-0.05");
  sub->add_option("--albedo-target", args->albedoTarget,
                  "texture edit: target foreground mean albedo, e.g. 0.6,0.45,0.4");
  sub->add_flag("--albedo-clamp", args->albedoClamp, "clamp the edited albedo to [0, 1]");
  sub->add_option("--shadow-bones", args->shadowBones,
                  "texture edit: bones whose directed occupancy is set to 0, e.g. 13,14,15");
  sub->add_option("--layers", args->layers,
                  "output layers: rgba albedo illum depth normal occupancy");
  sub->add_flag("--half", args->half, "half-float layers");
  sub->add_flag("--png-previews", args->pngPreviews, "an 8-bit sRGB PNG beside each EXR");
}

// The stream flags' conflicts, and the server's only avatar when none is named.
void checkStreamFlags(CLI::App* sub, RenderArgs* args) {
  if (!args->camera.empty() && sub->count("--size")) fail(kSizeWithCamera);
  for (const char* f :
       {"--light-scale", "--albedo-shift", "--albedo-target", "--albedo-clamp", "--shadow-bones"})
    if (!args->appearance.empty() && sub->count(f))
      fail(f,
           " conflicts with --appearance (the appearance holds the edit; give one or the other)");
  if (args->pngPreviews && args->encoding == "png")
    fail("--png-previews applies to EXR output (--encoding png already writes PNG frames)");
  if (args->avatar.empty()) args->avatar = soleRemoteAvatar(args->server);
}

std::string localAvatarPath(const std::string& arg, const std::string& what) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::exists(arg, ec)) return arg;
  const fs::path shipped = fs::path(defaultAsset(kDefaultAvatarRel)).parent_path();
  const bool bare = arg.find('/') == std::string::npos && !arg.empty();
  if (bare) {
    const fs::path named = shipped / (arg + ".avatar.safetensors");
    if (fs::exists(named, ec)) return named.string();
  }
  std::vector<std::string> names;
  for (auto& e : fs::directory_iterator(shipped, ec)) {
    const std::string n = avatarNameFromPath(e.path().filename().string());
    if (!n.empty()) names.push_back(n);
  }
  std::sort(names.begin(), names.end());
  std::string list;
  for (const std::string& n : names) list += (list.empty() ? "" : ", ") + n;
  fail(what, " '", arg, "': no such file", bare ? ", and no shipped avatar of that name" : "",
       " (shipped avatars, by name: ", list.empty() ? "none" : list, "; hvr avatars lists them)");
}

}  // namespace hvr::client
