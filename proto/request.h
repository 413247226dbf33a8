// One path from an API request to pixels, shared by hvr-server (Render, RenderSequence, RenderLive,
// ExportMesh), the local `hvr render` / `hvr bench` / `hvr mesh` and local batch jobs: a request in
// the API's units (metres, radians, pixels) is checked and converted to core render parameters (the
// network's units) once, here, and rendered through the same stages. "A local render equals the
// server's" holds by construction: both run these functions on the same hvr.v1 messages.
#pragma once
#include <grpcpp/grpcpp.h>

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "core/avatar/avatar.h"
#include "core/render/frame_cache.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"
#include "hvr/v1/hvr.pb.h"

namespace hvr::api {

// A validated request: everything the core needs.
struct ResolvedFrame {
  FrameInput input;
  Side side = Side::Right;  // the pose's hand (the other one than the avatar's renders mirrored)
  NeuralRenderParams params;
  bool autoFrame = true;
  // params.Th is scale x the pose's transl (else a framing's network-origin Th)
  bool thIsTransl = true;
  int size = 256;
  float distance = 0.5f;
};

struct RequestLimits {
  int maxImageSide = 2048;  // image width, height and automatic framing's size
};

// The stored appearance of an id for the caller (hvr-server's store): OK with *out filled, or the
// status to answer with (NOT_FOUND, PERMISSION_DENIED...). Local renders have no store (nullptr).
using AppearanceLookup =
    std::function<grpc::Status(const std::string& id, hvr::v1::Appearance* out)>;

// Checks frame f and options o for avatar av (named avatarName in the request) and fills *out.
// Errors are INVALID_ARGUMENT (or RESOURCE_EXHAUSTED for sizes above the limits) naming the field
// (prefixed with `field`, e.g. "frames[3]"), the expected and the actual value.
grpc::Status resolveFrame(const hvr::v1::Frame& f, const hvr::v1::RenderOptions& o,
                          const std::string& avatarName, const Avatar& av,
                          const RequestLimits& limits, const std::string& field,
                          const AppearanceLookup& appearances, ResolvedFrame* out);

// The stages of rendering a resolved frame (the server guards and times each one):
// 1. the pose's frame state, built for the avatar's hand (mirrored input for the other hand), from
//    `cache` when given;
std::shared_ptr<const FrameState> frameStateFor(const Avatar& av, const ResolvedFrame& rf,
                                                FrameCache* cache);
// 2. the camera in the avatar's world: automatic framing of state fs, or the request's camera
// (mirrored
//    for the other hand, smplx's transl moved to the network origin); rf->params gets it;
void placeCamera(const Avatar& av, const FrameState& fs, ResolvedFrame* rf);
// 3. the render, flipped back for the other hand; the image's attributes say what ran.
NeuralFrame renderPlaced(const Avatar& av, const FrameState& fs, const ResolvedFrame& rf);

// All three at once.
NeuralFrame renderFrame(const Avatar& av, ResolvedFrame rf, FrameCache* cache);

// One automatic framing for several frames (RenderSequence's framing, GetFraming, batch jobs): the
// camera and network origin that frame all of rfs's automatically framed frames at once
// (FRAMING_UNION: every such pose, left hands in the world they are shown in; FRAMING_FIRST: the
// first one's own). *any = false when no frame is automatically framed (then *out is left empty).
// Errors name the frame (field + "[i]") whose size or distance differs from the first such frame's.
grpc::Status sharedFraming(const Avatar& av, const std::vector<ResolvedFrame>& rfs,
                           hvr::v1::Framing framing, FrameCache* cache, const std::string& field,
                           hvr::v1::SharedFraming* out, bool* any);
// Intrinsics K (pixels) and the image size -> the API's Camera, with the world-to-camera rotation
// and translation (metres) when given: how every client, batch job and the server write a camera.
void writeCamera(const Mat3f& K, int width, int height, hvr::v1::Camera* out,
                 const Mat3f* R = nullptr, const Vec3f* tMetres = nullptr);
// Frame f, when automatically framed, given framing s (a frame with a camera stays as it is).
// Resolved again, it renders exactly as sharedFraming's frames: the same camera bits and network
// origin.
void applyFraming(const hvr::v1::SharedFraming& s, hvr::v1::Frame* f);
// *into becomes the union framing of its frames and a's (both framed at one size and distance), bit
// for bit what framing all of them at once gives. Throws hvr::Error for framings that do not fit
// together.
void mergeFramings(const hvr::v1::SharedFraming& a, hvr::v1::SharedFraming* into);

}  // namespace hvr::api
