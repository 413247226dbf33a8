#include "proto/request.h"

#include <cmath>
#include <optional>

#include "core/base/error.h"
#include "core/geometry/camera.h"
#include "core/hand/pose.h"
#include "proto/edit.h"

namespace hvr::api {

using grpc::Status;
using grpc::StatusCode;
namespace pb = hvr::v1;

Status resolveFrame(const pb::Frame& f, const pb::RenderOptions& o, const std::string& avatarName,
                    const Avatar& av, const RequestLimits& limits, const std::string& field,
                    const AppearanceLookup& appearances, ResolvedFrame* rf) {
  const pb::Pose& p = f.pose();
  if (p.hand_pose_size() != 45)
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.hand_pose has " +
                                                    std::to_string(p.hand_pose_size()) +
                                                    " values, expected 45");
  if (p.global_orient_size() != 0 && p.global_orient_size() != 3)
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.global_orient has " +
                                                    std::to_string(p.global_orient_size()) +
                                                    " values, expected 3");
  if (p.transl_size() != 0 && p.transl_size() != 3)
    return Status(
        StatusCode::INVALID_ARGUMENT,
        field + ".pose.transl has " + std::to_string(p.transl_size()) + " values, expected 3");
  for (int i = 0; i < 45; ++i)
    if (!std::isfinite(p.hand_pose(i)) || std::abs(p.hand_pose(i)) > 100)
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + ".pose.hand_pose[" + std::to_string(i) + "] is " +
                        std::to_string(p.hand_pose(i)) +
                        ", expected a finite angle in radians (|x| <= 100)");
  if (!finiteAll(p.global_orient()) || !finiteAll(p.transl()))
    return Status(StatusCode::INVALID_ARGUMENT,
                  field + ".pose.global_orient and .transl must be finite");
  for (int i = 0; i < p.transl_size(); ++i)
    if (std::abs(p.transl(i)) > kMaxTranslationM)
      return Status(StatusCode::INVALID_ARGUMENT,
                    fmtRange((field + ".pose.transl[" + std::to_string(i) + "]").c_str(),
                             p.transl(i), -kMaxTranslationM, kMaxTranslationM));
  if (!parseTranslOrigin(p.transl_origin(), &rf->params.translOrigin))
    return Status(StatusCode::INVALID_ARGUMENT,
                  field + ".pose.transl_origin is " + echo(p.transl_origin(), 40) +
                      ", expected \"mano\" (the default: smplx's transl) or \"middle_mcp\"");
  if (p.side() == "left")
    rf->side = Side::Left;
  else if (p.side().empty() || p.side() == "right")
    rf->side = Side::Right;
  else
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.side is " + echo(p.side(), 40) +
                                                    ", expected \"right\" or \"left\"");
  for (int i = 0; i < 45; ++i) rf->input.pose45[i] = p.hand_pose(i);
  if (p.global_orient_size() == 3)
    rf->input.root = Vec3f(p.global_orient(0), p.global_orient(1), p.global_orient(2));
  rf->input.seed = o.seed();
  NeuralRenderParams& np = rf->params;
  if (!pb::Sampling_IsValid(o.sampling()))
    return Status(StatusCode::INVALID_ARGUMENT,
                  "options.sampling is " + std::to_string(int(o.sampling())) +
                      ", expected SAMPLING_REFERENCE (0) or SAMPLING_FAST (1)");
  if (!pb::Encoding_IsValid(o.output().encoding()))
    return Status(
        StatusCode::INVALID_ARGUMENT,
        "options.output.encoding is " + std::to_string(int(o.output().encoding())) +
            ", expected ENCODING_EXR_PIZ (0), _ZIP (1), _NONE (2), _DWAA (3) or ENCODING_PNG (4)");
  np.sampling = o.sampling() == pb::SAMPLING_FAST ? Sampling::Fast : Sampling::Reference;
  if (o.samples() != 0 && (o.samples() < 2 || o.samples() > 1024))
    return Status(StatusCode::INVALID_ARGUMENT, fmtRange("options.samples", o.samples(), 2, 1024));
  if (o.samples()) np.fastSamples = int(o.samples());
  switch (o.precision()) {
    case pb::PRECISION_AUTO: np.precision = PrecisionRequest::Auto; break;
    case pb::PRECISION_F32: np.precision = PrecisionRequest::F32; break;
    case pb::PRECISION_BF16: np.precision = PrecisionRequest::BF16; break;
    default:
      return Status(StatusCode::INVALID_ARGUMENT,
                    "options.precision is " + std::to_string(int(o.precision())) +
                        ", expected PRECISION_AUTO (0), PRECISION_F32 (1) or PRECISION_BF16 (2)");
  }
  if (np.sampling == Sampling::Reference && np.precision == PrecisionRequest::BF16)
    return Status(StatusCode::INVALID_ARGUMENT,
                  "options.precision is PRECISION_BF16 but reference sampling always runs f32; use "
                  "SAMPLING_FAST or PRECISION_AUTO");
  np.perBoneOccupancy = o.bone_occupancy();
  if (o.has_edit()) {
    std::string e = validateEdit(o.edit(), "options.edit");
    if (!e.empty()) return Status(StatusCode::INVALID_ARGUMENT, e);
    np.edit = toRenderEdit(o.edit());
  } else if (!o.appearance_id().empty()) {
    if (!appearances)
      return Status(
          StatusCode::INVALID_ARGUMENT,
          "options.appearance_id " + echo(o.appearance_id()) +
              ": appearances are stored on hvr-server; render there, or give the edit itself");
    pb::Appearance app;
    if (Status e = appearances(o.appearance_id(), &app); !e.ok()) return e;
    if (app.avatar() != avatarName)
      return Status(StatusCode::INVALID_ARGUMENT, "options.appearance_id " +
                                                      echo(o.appearance_id()) +
                                                      " belongs to avatar " + echo(app.avatar()));
    np.edit = toRenderEdit(app.edit());
  }
  if (o.output().chunk_bytes() > (3u << 20))
    return Status(StatusCode::INVALID_ARGUMENT,
                  fmtRange("options.output.chunk_bytes", o.output().chunk_bytes(), 0, 3 << 20));
  for (const std::string& l : o.output().layers())
    if (l != "rgba" && l != "albedo" && l != "illum" && l != "depth" && l != "normal" &&
        l != "occupancy")
      return Status(StatusCode::INVALID_ARGUMENT,
                    "options.output.layers has " + echo(l, 40) +
                        ", allowed rgba, albedo, illum, depth, normal, occupancy");
  if (o.output().encoding() == pb::ENCODING_PNG)
    if (std::string e = pngLayersError({o.output().layers().begin(), o.output().layers().end()});
        !e.empty())
      return Status(StatusCode::INVALID_ARGUMENT, "options.output.layers " + e);
  if (f.has_camera()) {
    const pb::Camera& c = f.camera();
    if (c.width() == 0 || c.height() == 0)
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + ".camera.width/height are " + std::to_string(c.width()) + "x" +
                        std::to_string(c.height()) + ", allowed 1 .. " +
                        std::to_string(limits.maxImageSide));
    if (int64_t(c.width()) > limits.maxImageSide || int64_t(c.height()) > limits.maxImageSide)
      return Status(StatusCode::RESOURCE_EXHAUSTED,
                    field + ".camera is " + std::to_string(c.width()) + "x" +
                        std::to_string(c.height()) + ", larger than the server's max image side " +
                        std::to_string(limits.maxImageSide));
    if (!(c.fx() > 0) || !(c.fy() > 0) || !std::isfinite(c.fx()) || !std::isfinite(c.fy()) ||
        !std::isfinite(c.cx()) || !std::isfinite(c.cy()))
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + ".camera: fx, fy must be finite and > 0, cx, cy finite");
    if ((c.rotation_size() != 0 && c.rotation_size() != 9) ||
        (c.translation_size() != 0 && c.translation_size() != 3))
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + ".camera.rotation needs 9 values and .translation 3 (or none)");
    if (!finiteAll(c.rotation()) || !finiteAll(c.translation()))
      return Status(StatusCode::INVALID_ARGUMENT, field + ".camera values must be finite");
    for (int i = 0; i < c.translation_size(); ++i)
      if (std::abs(c.translation(i)) > kMaxTranslationM)
        return Status(StatusCode::INVALID_ARGUMENT,
                      fmtRange((field + ".camera.translation[" + std::to_string(i) + "]").c_str(),
                               c.translation(i), -kMaxTranslationM, kMaxTranslationM));
    np.cam.K << c.fx(), 0, c.cx(), 0, c.fy(), c.cy(), 0, 0, 1;
    np.cam.width = int(c.width());
    np.cam.height = int(c.height());
    if (c.rotation_size() == 9)
      for (int i = 0; i < 9; ++i) np.cam.R(i / 3, i % 3) = c.rotation(i);
    Mat3f R = np.cam.R;
    if ((R * R.transpose() - Mat3f::Identity()).cwiseAbs().maxCoeff() > 1e-3f ||
        R.determinant() < 0)
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + ".camera.rotation is not a rotation matrix");
    if (c.translation_size() == 3)
      np.cam.T = Vec3f(c.translation(0), c.translation(1), c.translation(2)) * av.cfg.scale;
    if (p.transl_size() == 3) np.Th = Vec3f(p.transl(0), p.transl(1), p.transl(2)) * av.cfg.scale;
    if (f.network_origin_size() != 0) {
      if (f.network_origin_size() != 3 || !finiteAll(f.network_origin()))
        return Status(StatusCode::INVALID_ARGUMENT, field + ".network_origin has " +
                                                        std::to_string(f.network_origin_size()) +
                                                        " values, expected 3 finite (metres)");
      for (int i = 0; i < 3; ++i)
        if (std::abs(f.network_origin(i)) > kMaxTranslationM)
          return Status(StatusCode::INVALID_ARGUMENT,
                        fmtRange((field + ".network_origin[" + std::to_string(i) + "]").c_str(),
                                 f.network_origin(i), -kMaxTranslationM, kMaxTranslationM));
      np.Th = Vec3f(f.network_origin(0), f.network_origin(1), f.network_origin(2)) * av.cfg.scale;
      rf->thIsTransl = false;  // the network origin itself (no smplx transl conversion)
    }
    rf->autoFrame = false;
    if (f.ray_box_size() != 0) {
      if (f.ray_box_size() != 6 || !finiteAll(f.ray_box()))
        return Status(StatusCode::INVALID_ARGUMENT,
                      field + ".ray_box has " + std::to_string(f.ray_box_size()) +
                          " values, expected 6 finite (min xyz, max xyz)");
      const Vec3f lo(f.ray_box(0), f.ray_box(1), f.ray_box(2)),
          hi(f.ray_box(3), f.ray_box(4), f.ray_box(5));
      if (!(lo.array() < hi.array()).all())
        return Status(StatusCode::INVALID_ARGUMENT,
                      field + ".ray_box min must be below max on every axis");
      np.rayBox = std::make_pair(Vec3f(lo * av.cfg.scale), Vec3f(hi * av.cfg.scale));
    }
  } else {
    if (f.network_origin_size() != 0)
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + ".network_origin needs a camera (it places the hand for that camera)");
    rf->size = f.size() ? int(f.size()) : 256;
    if (int64_t(f.size()) > limits.maxImageSide)
      return Status(StatusCode::RESOURCE_EXHAUSTED,
                    field + ".size is " + std::to_string(f.size()) +
                        ", larger than the server's max image side " +
                        std::to_string(limits.maxImageSide));
    if (rf->size < 8)
      return Status(StatusCode::INVALID_ARGUMENT,
                    fmtRange((field + ".size").c_str(), rf->size, 8, limits.maxImageSide));
    rf->distance = f.distance() == 0 ? 0.5f : f.distance();
    if (!(rf->distance >= 0.05f && rf->distance <= 100.f))
      return Status(StatusCode::INVALID_ARGUMENT,
                    fmtRange((field + ".distance").c_str(), rf->distance, 0.05, 100));
  }
  return Status::OK;
}

std::shared_ptr<const FrameState> frameStateFor(const Avatar& av, const ResolvedFrame& rf,
                                                FrameCache* cache) {
  const HandSide hs(av, rf.input, rf.side);
  FrameInput in = hs.stateInput();
  in.precision = resolveGemm(av, rf.params.sampling, rf.params.precision).precision;
  if (cache) return cache->get(av, in);
  return std::make_shared<const FrameState>(buildFrame(av, in));
}

void placeCamera(const Avatar& av, const FrameState& fs, ResolvedFrame* rf) {
  if (rf->autoFrame) {
    autoFrame(fs, rf->size, rf->distance * av.cfg.scale, &rf->params.cam, &rf->params.Th);
  } else {
    const HandSide hs(av, rf->input, rf->side);
    hs.intoAvatarWorld(&rf->params, fs, rf->thIsTransl);
  }
}

NeuralFrame renderPlaced(const Avatar& av, const FrameState& fs, const ResolvedFrame& rf) {
  const HandSide hs(av, rf.input, rf.side);
  NeuralFrame fr = renderNeural(av, fs, rf.params);
  if (fr.stats.cancelled) return fr;
  hs.finish(&fr, rf.params);
  fr.image.attributes["mode"] = "neural";  // (avatar, seed, pose, camera, edit: renderNeural's)
  return fr;
}

void writeCamera(const Mat3f& K, int width, int height, pb::Camera* out, const Mat3f* R,
                 const Vec3f* tMetres) {
  out->set_fx(K(0, 0));
  out->set_fy(K(1, 1));
  out->set_cx(K(0, 2));
  out->set_cy(K(1, 2));
  out->set_width(uint32_t(width));
  out->set_height(uint32_t(height));
  if (R)
    for (int i = 0; i < 9; ++i) out->add_rotation((*R)(i / 3, i % 3));
  if (tMetres)
    for (int i = 0; i < 3; ++i) out->add_translation((*tMetres)[i]);
}

namespace {

void writeFraming(const NeuralCamera& cam, const FramingBounds& b, float distanceM,
                  pb::SharedFraming* out) {
  writeCamera(cam.K, cam.width, cam.height, out->mutable_camera());
  for (float v : {0.f, 0.f, distanceM}) out->add_network_origin(v);
  for (float v : {b.x0, b.x1, b.y0, b.y1}) out->add_bounds(v);
}

}  // namespace

Status sharedFraming(const Avatar& av, const std::vector<ResolvedFrame>& rfs, pb::Framing framing,
                     FrameCache* cache, const std::string& field, pb::SharedFraming* out,
                     bool* any) {
  *any = false;
  if (framing == pb::FRAMING_EACH)
    return Status(StatusCode::INVALID_ARGUMENT,
                  "framing FRAMING_EACH frames every frame anew: nothing to share");
  if (!pb::Framing_IsValid(framing))
    return Status(StatusCode::INVALID_ARGUMENT,
                  "framing is " + std::to_string(int(framing)) +
                      ", expected FRAMING_UNION (0) or FRAMING_FIRST (1)");
  const ResolvedFrame* ref = nullptr;
  std::optional<FramingBounds> bounds;
  for (size_t i = 0; i < rfs.size(); ++i) {
    const ResolvedFrame& rf = rfs[i];
    if (!rf.autoFrame) continue;
    if (!ref) {
      ref = &rf;
      bounds.emplace(rf.distance * av.cfg.scale);
    } else if (rf.size != ref->size || rf.distance != ref->distance) {
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + "[" + std::to_string(i) + "] asks for automatic framing at size " +
                        std::to_string(rf.size) + ", distance " + std::to_string(rf.distance) +
                        " m, but the first such frame has size " + std::to_string(ref->size) +
                        ", distance " + std::to_string(ref->distance) +
                        " m; one framing needs one size and distance (or framing FRAMING_EACH)");
    }
    if (framing == pb::FRAMING_FIRST && &rf != ref) continue;
    try {
      bounds->add(*frameStateFor(av, rf, cache),
                  HandSide(av, rf.input, rf.side).mirror);  // (one state at a time)
    } catch (const hvr::Error& e) {
      return Status(StatusCode::INVALID_ARGUMENT,
                    field + "[" + std::to_string(i) + "]: " + e.what());
    }
  }
  if (!ref) return Status::OK;
  NeuralCamera cam;
  Vec3f Th;
  bounds->frame(ref->size, &cam, &Th);
  // The framing is a camera at the origin looking down +z (no rotation, no translation) and the
  // network origin at (0, 0, distance): written so that resolving it gives these bits again (the
  // metres value the frames asked for, scaled as automatic framing scales it).
  if (!cam.R.isIdentity() || !cam.T.isZero() || Th != Vec3f(0, 0, ref->distance * av.cfg.scale))
    return Status(
        StatusCode::INTERNAL,
        "framing: automatic framing moved the camera; the shared framing cannot express it");
  writeFraming(cam, *bounds, ref->distance, out);
  *any = true;
  return Status::OK;
}

void mergeFramings(const pb::SharedFraming& a, pb::SharedFraming* into) {
  if (a.bounds_size() != 4 || into->bounds_size() != 4 || a.network_origin_size() != 3 ||
      into->network_origin_size() != 3)
    fail("framing: bounds and network origin missing (expected 4 and 3 values)");
  if (a.camera().width() != into->camera().width() ||
      a.network_origin(2) != into->network_origin(2))
    fail("framing: framings of different size or distance cannot be merged");
  FramingBounds b(0.f);
  b.x0 = std::min(a.bounds(0), into->bounds(0));
  b.x1 = std::max(a.bounds(1), into->bounds(1));
  b.y0 = std::min(a.bounds(2), into->bounds(2));
  b.y1 = std::max(a.bounds(3), into->bounds(3));
  b.empty = false;
  NeuralCamera cam;
  Vec3f Th;
  b.frame(int(a.camera().width()), &cam, &Th);
  const float distance = a.network_origin(2);
  into->Clear();
  writeFraming(cam, b, distance, into);
}

void applyFraming(const pb::SharedFraming& s, pb::Frame* f) {
  if (f->has_camera()) return;
  *f->mutable_camera() = s.camera();
  *f->mutable_network_origin() = s.network_origin();
}

NeuralFrame renderFrame(const Avatar& av, ResolvedFrame rf, FrameCache* cache) {
  const auto fs = frameStateFor(av, rf, cache);
  placeCamera(av, *fs, &rf);
  return renderPlaced(av, *fs, rf);
}

}  // namespace hvr::api
