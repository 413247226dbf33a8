// hvr-server's rendering handlers: Render, RenderSequence, GetFraming and ExportMesh, and what they
// share with RenderLive (render_live.cpp) - a frame rendered in its admission slot (renderFrame)
// and chunked streaming (stream).
#include <tbb/task_arena.h>

#include <chrono>
#include <cmath>
#include <condition_variable>
#include <thread>
#include <type_traits>

#include <nlohmann/json.hpp>

#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/geometry/camera.h"
#include "core/render/frame_state.h"
#include "core/render/mesh_export.h"
#include "proto/edit.h"
#include "server/handler.h"
#include "server/service.h"

namespace hvr::server {

namespace pb = hvr::v1;
using Clock = std::chrono::steady_clock;

namespace {
using api::finiteAll;
using api::fmtRange;
}  // namespace

Status HandRendererService::renderFrame(grpc::ServerContext* ctx, const Tenant& tenant,
                                        const Avatar& av, const ResolvedFrame& rfIn,
                                        const pb::RenderOptions& o, uint32_t index,
                                        Clock::time_point callEnd, pb::FrameHeader* h,
                                        std::vector<uint8_t>* bytes, FrameCache* states) {
  // The tenant's own quota of frames queued or rendering.
  struct TenantFrames {
    std::mutex* mu;
    std::map<std::string, int>* m;
    std::string name;
    ~TenantFrames() {
      if (!mu) return;
      std::lock_guard<std::mutex> lock(*mu);
      if (--(*m)[name] == 0) m->erase(name);
    }
  } quota{nullptr, &tenantFrames_, tenant.name};
  if (tenant.maxConcurrent > 0) {
    std::lock_guard<std::mutex> lock(tenantMu_);
    int& n = tenantFrames_[tenant.name];
    if (n >= tenant.maxConcurrent) {
      metrics_.rejected("tenant_quota");
      return Status(StatusCode::RESOURCE_EXHAUSTED,
                    "tenant " + api::echo(tenant.name) + " has " + std::to_string(n) +
                        " frames queued or rendering, its max_concurrent; retry later");
    }
    ++n;
    quota.mu = &tenantMu_;
  }
  // A slot for this frame only, in the tenant's (or, without authentication, the connection's)
  // turn.
  std::unique_ptr<AdmissionQueue::Ticket> ticket;
  if (Status s = acquireSlot(ctx, tenant, callEnd, &ticket); !s.ok()) return s;
  h->set_queue_ms(ticket->queueMs());
  ResolvedFrame rf = rfIn;
  auto t0 = Clock::now();
  std::shared_ptr<const FrameState> fs;
  try {
    fs = api::frameStateFor(av, rf, states ? states : &cache_);
  } catch (...) {
    return fromException("pose");
  }
  const double frameMs = msSince(t0);
  try {
    api::placeCamera(av, *fs, &rf);
  } catch (...) {
    return fromException("frame");
  }
  rf.params.cancelled = [ctx, callEnd] { return ctx->IsCancelled() || Clock::now() > callEnd; };
  NeuralFrame fr;
  t0 = Clock::now();
  try {
    tbb::task_arena arena(opt_.threadsPerRender > 0 ? opt_.threadsPerRender
                                                    : tbb::task_arena::automatic);
    arena.execute([&] { fr = api::renderPlaced(av, *fs, rf); });
  } catch (...) {
    return fromException("render");
  }
  if (fr.stats.cancelled) {
    if (ctx->IsCancelled()) return Status(StatusCode::CANCELLED, "render cancelled by the client");
    return Status(StatusCode::DEADLINE_EXCEEDED, "render stopped at the deadline");
  }
  const double renderMs = msSince(t0);
  metrics_.frame(renderMs / 1000, fr.stats.samples);
  if (!o.appearance_id()
           .empty()) {  // the rest of the header is renderNeural's, as for local renders
    nlohmann::json edit = nlohmann::json::parse(fr.image.attributes["edit"]);
    edit["appearance_id"] = o.appearance_id();
    fr.image.attributes["edit"] = edit.dump();
  }
  ticket.reset();  // encoding needs no slot
  std::vector<std::string> chans;
  try {
    *bytes = api::encodeOutput(fr.image, o.output(), &chans);
  } catch (...) {
    return fromException("encode");
  }
  h->set_index(index);
  h->set_width(uint32_t(fr.image.width));
  h->set_height(uint32_t(fr.image.height));
  for (auto& c : chans) h->add_channels(c);
  h->set_encoding(pb::Encoding_Name(o.output().encoding()));
  h->set_encoded_bytes(bytes->size());
  h->set_frame_state_ms(frameMs);
  h->set_render_ms(renderMs);
  h->set_samples(fr.stats.samples);
  h->set_pair_evaluations(fr.stats.pairEvals);
  h->set_shaded_samples(fr.stats.shaded);
  return Status::OK;
}

Status HandRendererService::Render(grpc::ServerContext* ctx, const pb::RenderRequest* q,
                                   grpc::ServerWriter<pb::FrameChunk>* w) {
  return handled(ctx, "Render", q->avatar(), [&](Tenant& tenant, Call& call) -> Status {
    const auto callEnd = callDeadline(ctx, opt_.defaultDeadlineS);
    auto av = reg_->get(q->avatar());
    if (!av) return notFound(q->avatar());
    ResolvedFrame rf;
    if (Status e = resolve(q->frame(), q->options(), q->avatar(), *av, tenant, "frame", &rf);
        !e.ok())
      return e;
    call.fields.push_back(
        {"sampling", rf.params.sampling == Sampling::Fast ? "fast" : "reference"});
    pb::FrameHeader h;
    std::vector<uint8_t> bytes;
    Status e = renderFrame(ctx, tenant, *av, rf, q->options(), 0, callEnd, &h, &bytes);
    call.queueMs = h.queue_ms();
    if (!e.ok()) return e;
    call.fields.push_back({"size", std::to_string(h.width()) + "x" + std::to_string(h.height())});
    call.samples = h.samples();
    if (!stream(w, h, bytes, q->options().output().chunk_bytes()))
      return Status(StatusCode::CANCELLED, "client went away");
    return Status::OK;
  });
}

Status HandRendererService::RenderSequence(grpc::ServerContext* ctx,
                                           const pb::RenderSequenceRequest* q,
                                           grpc::ServerWriter<pb::FrameChunk>* w) {
  return handled(ctx, "RenderSequence", q->avatar(), [&](Tenant& tenant, Call& call) -> Status {
    call.fields.push_back({"frames", std::to_string(q->frames_size())});
    call.fields.push_back({"frames", std::to_string(q->frames_size())});
    StreamSlot slot(&streams_, opt_.maxStreams);
    if (!slot.ok) {
      metrics_.rejected("streams");
      return streamsExhausted(opt_.maxStreams);
    }
    // the whole sequence, not each frame
    const auto callEnd = callDeadline(ctx, opt_.defaultDeadlineS);
    auto av = reg_->get(q->avatar());
    if (!av) return notFound(q->avatar());
    if (Status e = frameCount(q->frames_size()); !e.ok()) return e;
    std::vector<ResolvedFrame> rfs(size_t(q->frames_size()));
    for (int i = 0; i < q->frames_size(); ++i)
      if (Status e = resolve(q->frames(i), q->options(), q->avatar(), *av, tenant,
                             "frames[" + std::to_string(i) + "]", &rfs[size_t(i)]);
          !e.ok())
        return e;
    if (!pb::Framing_IsValid(q->framing()))
      return Status(StatusCode::INVALID_ARGUMENT,
                    "framing is " + std::to_string(int(q->framing())) +
                        ", expected FRAMING_UNION (0), FRAMING_FIRST (1) or FRAMING_EACH (2)");
    if (q->framing() != pb::FRAMING_EACH) {
      // One camera for the automatically framed frames: each is resolved again with it, as a client
      // that got it from GetFraming would send it.
      pb::SharedFraming sf;
      bool any = false;
      if (Status e = api::sharedFraming(*av, rfs, q->framing(), &cache_, "frames", &sf, &any);
          !e.ok())
        return e;
      for (int i = 0; any && i < q->frames_size(); ++i) {
        if (!rfs[size_t(i)].autoFrame) continue;
        pb::Frame f = q->frames(i);
        api::applyFraming(sf, &f);
        if (Status e = resolve(f, q->options(), q->avatar(), *av, tenant,
                               "frames[" + std::to_string(i) + "]", &rfs[size_t(i)]);
            !e.ok())
          return e;
      }
    }
    for (int i = 0; i < q->frames_size(); ++i) {
      pb::FrameHeader h;
      std::vector<uint8_t> bytes;
      Status e = renderFrame(ctx, tenant, *av, rfs[size_t(i)], q->options(), uint32_t(i), callEnd,
                             &h, &bytes);  // a slot per frame
      call.queueMs += h.queue_ms();
      if (!e.ok()) return e;
      call.samples += h.samples();
      if (!stream(w, h, bytes, q->options().output().chunk_bytes()))
        return Status(StatusCode::CANCELLED, "client went away");
    }
    return Status::OK;
  });
}

Status HandRendererService::GetFraming(grpc::ServerContext* ctx, const pb::GetFramingRequest* q,
                                       pb::SharedFraming* out) {
  return handled(ctx, "GetFraming", q->avatar(), [&](Tenant& tenant, Call& call) -> Status {
    call.fields.push_back({"frames", std::to_string(q->frames_size())});
    call.fields.push_back({"frames", std::to_string(q->frames_size())});
    auto av = reg_->get(q->avatar());
    if (!av) return notFound(q->avatar());
    if (Status e = frameCount(q->frames_size()); !e.ok()) return e;
    std::vector<ResolvedFrame> rfs(size_t(q->frames_size()));
    const pb::RenderOptions o;  // (the frames' poses and framing only)
    for (int i = 0; i < q->frames_size(); ++i)
      if (Status e = resolve(q->frames(i), o, q->avatar(), *av, tenant,
                             "frames[" + std::to_string(i) + "]", &rfs[size_t(i)]);
          !e.ok())
        return e;
    // Every pose's frame state: work like a render's, so it waits for a render slot.
    std::unique_ptr<AdmissionQueue::Ticket> ticket;
    if (Status e = acquireSlot(ctx, tenant, callDeadline(ctx, opt_.defaultDeadlineS), &ticket);
        !e.ok())
      return e;
    bool any = false;
    if (Status e = api::sharedFraming(*av, rfs, q->framing(), &cache_, "frames", out, &any);
        !e.ok())
      return e;
    if (!any)
      return Status(StatusCode::INVALID_ARGUMENT,
                    "frames: every frame has a camera; nothing to frame");
    return Status::OK;
  });
}

Status HandRendererService::ExportMesh(grpc::ServerContext* ctx, const pb::ExportMeshRequest* q,
                                       grpc::ServerWriter<pb::MeshChunk>* w) {
  return handled(ctx, "ExportMesh", q->avatar(), [&](Tenant& tenant, Call& call) -> Status {
    const auto callEnd = callDeadline(ctx, opt_.defaultDeadlineS);
    std::shared_ptr<const Avatar> av;
    ResolvedFrame rf;
    MeshExportOptions opt;
    if (Status e = validateMesh(*q, tenant, &rf, &opt, &av); !e.ok()) return e;
    call.fields.push_back({"resolution", std::to_string(opt.resolution)});
    // A render slot for the grid's evaluation, in the tenant's (or connection's) turn.
    std::unique_ptr<AdmissionQueue::Ticket> ticket;
    if (Status e = acquireSlot(ctx, tenant, callEnd, &ticket); !e.ok()) return e;
    call.queueMs = ticket->queueMs();
    const HandSide hs(*av, rf.input, rf.side);
    std::shared_ptr<const FrameState> fs;
    try {
      fs = cache_.get(*av, hs.stateInput());
    } catch (...) {
      return fromException("pose");
    }
    opt.cancelled = [ctx, callEnd] { return ctx->IsCancelled() || Clock::now() > callEnd; };
    ExtractedMesh m;
    const auto t0 = Clock::now();
    try {
      tbb::task_arena arena(opt_.threadsPerRender > 0 ? opt_.threadsPerRender
                                                      : tbb::task_arena::automatic);
      arena.execute([&] { m = avatarMesh(*av, *fs, opt); });
    } catch (...) {
      return fromException("mesh");
    }
    if (m.cancelled) {
      if (ctx->IsCancelled())
        return Status(StatusCode::CANCELLED, "mesh export cancelled by the client");
      return Status(StatusCode::DEADLINE_EXCEEDED, "mesh export stopped at the deadline");
    }
    const double meshMs = msSince(t0);
    ticket.reset();
    if (hs.mirror) mirrorMesh(&m);
    const pb::Pose& p = q->pose();
    const Vec3f transl =
        p.transl_size() == 3 ? Vec3f(p.transl(0), p.transl(1), p.transl(2)) : Vec3f::Zero();
    m.V.rowwise() += hs.meshTranslation(*fs, transl, rf.params.translOrigin).transpose();
    std::string bytes;
    try {
      bytes = q->format() == pb::MESH_FORMAT_PLY   ? encodePly(m)
              : q->format() == pb::MESH_FORMAT_OBJ ? encodeObj(m)
                                                   : encodeGlb(m);
    } catch (...) {
      return fromException("encode");
    }
    pb::MeshHeader h;
    h.set_vertices(uint32_t(m.V.rows()));
    h.set_triangles(uint32_t(m.F.rows()));
    h.set_voxel_m(m.voxel);
    h.set_encoded_bytes(bytes.size());
    h.set_format(q->format() == pb::MESH_FORMAT_PLY   ? "ply"
                 : q->format() == pb::MESH_FORMAT_OBJ ? "obj"
                                                      : "glb");
    h.set_queue_ms(call.queueMs);
    h.set_mesh_ms(meshMs);
    h.set_closed(isClosedManifold(m));
    call.fields.push_back({"triangles", std::to_string(m.F.rows())});
    if (!writeChunks<pb::MeshChunk>(w, h, bytes, q->chunk_bytes()))
      return Status(StatusCode::CANCELLED, "client went away");
    return Status::OK;
  });
}

}  // namespace hvr::server
