#include "server/service.h"

#include <chrono>
#include <cstdio>

#include "core/base/error.h"
#include "core/render/frame_state.h"
#include "proto/edit.h"
#include "server/handler.h"

namespace hvr::server {

namespace pb = hvr::v1;
using Clock = std::chrono::steady_clock;

namespace {
using api::fmtRange;
}  // namespace

HandRendererService::HandRendererService(ServerOptions opt, std::shared_ptr<AvatarRegistry> reg,
                                         std::shared_ptr<const TokenStore> tokens)
    : opt_(std::move(opt)),
      reg_(std::move(reg)),
      cache_(opt_.frameCache),
      queue_(AdmissionQueue::Options{opt_.maxConcurrent, opt_.maxQueued, opt_.queueTimeoutS}),
      tokens_(tokens ? std::move(tokens) : std::make_shared<const TokenStore>()),
      apps_(opt_.maxAppearances) {}

Status HandRendererService::authenticate(grpc::ServerContext* ctx, Tenant* t, Call& call) const {
  Status s = tokens_->authenticate(ctx, t);
  if (s.ok() && !t->name.empty()) call.fields.push_back({"tenant", t->name});
  return s;
}

void HandRendererService::log(const Call& c, const Status& s) {
  metrics_.call(c.rpc, int(s.error_code()));
  if (opt_.quiet) return;
  std::string line = "hvr-server: id=" + std::to_string(c.id) + " rpc=" + c.rpc +
                     " peer=" + api::echo(c.peer) + " avatar=" + api::echo(c.avatar);
  for (auto& [k, v] : c.fields) line += " " + k + "=" + v;
  char tail[160];
  std::snprintf(tail, sizeof tail, " ms=%.1f queue_ms=%.1f samples=%lld code=%s",
                std::chrono::duration<double, std::milli>(Clock::now() - c.t0).count(), c.queueMs,
                (long long)c.samples, s.ok() ? "OK" : std::to_string(int(s.error_code())).c_str());
  line += tail;
  if (!s.ok()) line += " error=" + api::echo(s.error_message(), 300);
  line += "\n";
  std::fputs(line.c_str(),
             stderr);  // one write per line: lines of concurrent calls do not interleave
}

Status HandRendererService::notFound(const std::string& avatar) const {
  std::string served;
  for (auto& n : reg_->names()) served += (served.empty() ? "" : ", ") + api::echo(n, 64);
  return Status(StatusCode::NOT_FOUND, "avatar " + api::echo(avatar) + " not found; served: " +
                                           (served.empty() ? "none" : served));
}

Clock::time_point HandRendererService::callDeadline(grpc::ServerContext* ctx,
                                                    double defaultS) const {
  const auto now = Clock::now();
  const auto cap = now + std::chrono::milliseconds(int64_t(opt_.maxCallS * 1000));
  auto end = now + std::chrono::milliseconds(int64_t(defaultS * 1000));
  const auto d = ctx->deadline();
  if (d != std::chrono::system_clock::time_point::max()) {
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(d - std::chrono::system_clock::now());
    end = now + std::max(left, std::chrono::milliseconds(0));
  }
  return std::min(end, cap);
}

Status HandRendererService::resolve(const pb::Frame& f, const pb::RenderOptions& o,
                                    const std::string& avatarName, const Avatar& av,
                                    const Tenant& tenant, const std::string& field,
                                    ResolvedFrame* rf) {
  // The caller's stored appearances (owner-scoped when authentication is on).
  auto appearances = [&](const std::string& id, pb::Appearance* out) {
    return apps_.get(id, tenant, out);
  };
  return api::resolveFrame(f, o, avatarName, av, api::RequestLimits{opt_.maxImageSide}, field,
                           appearances, rf);
}

Status HandRendererService::validate(const pb::RenderRequest& q, ResolvedFrame* out) {
  return guarded([&] {
    auto av = reg_->get(q.avatar());
    if (!av) return notFound(q.avatar());
    return resolve(q.frame(), q.options(), q.avatar(), *av, Tenant{}, "frame", out);
  });
}

Status HandRendererService::validateMesh(const pb::ExportMeshRequest& q, const Tenant& tenant,
                                         ResolvedFrame* rf, MeshExportOptions* opt,
                                         std::shared_ptr<const Avatar>* avatar) {
  return guarded([&]() -> Status {
    auto av = reg_->get(q.avatar());
    if (!av) return notFound(q.avatar());
    if (avatar) *avatar = av;
    // The pose is checked as for renders (the same messages, under "request.pose").
    pb::Frame f;
    *f.mutable_pose() = q.pose();
    pb::RenderOptions o;
    o.set_seed(q.seed());
    if (Status e = resolve(f, o, q.avatar(), *av, tenant, "request", rf); !e.ok()) return e;
    if (q.resolution() != 0 && (q.resolution() < 8 || q.resolution() > 256))
      return Status(StatusCode::INVALID_ARGUMENT,
                    fmtRange("request.resolution", q.resolution(), 8, 256));
    if (q.resolution()) opt->resolution = int(q.resolution());
    if (q.level() != 0.f) {
      if (!(q.level() > 0.f && q.level() < 1.f))
        return Status(StatusCode::INVALID_ARGUMENT,
                      "request.level is " + std::to_string(q.level()) +
                          ", expected an occupancy in (0, 1) (0 = 0.5)");
      opt->level = q.level();
    }
    if (!pb::MeshFormat_IsValid(q.format()))
      return Status(
          StatusCode::INVALID_ARGUMENT,
          "request.format is " + std::to_string(int(q.format())) +
              ", expected MESH_FORMAT_GLB (0), MESH_FORMAT_PLY (1) or MESH_FORMAT_OBJ (2)");
    if (q.chunk_bytes() > (3u << 20))
      return Status(StatusCode::INVALID_ARGUMENT,
                    fmtRange("request.chunk_bytes", q.chunk_bytes(), 0, 3 << 20));
    opt->colour = !q.no_colour();
    return Status::OK;
  });
}

Status HandRendererService::acquireSlot(grpc::ServerContext* ctx, const Tenant& tenant,
                                        Clock::time_point callEnd,
                                        std::unique_ptr<AdmissionQueue::Ticket>* ticket) {
  const std::string key = tenant.name.empty() ? clientKey(ctx) : "tenant:" + tenant.name;
  Status s = queue_.acquire(
      key, [ctx] { return ctx->IsCancelled(); }, callEnd, ticket);
  if (s.error_code() == StatusCode::RESOURCE_EXHAUSTED) metrics_.rejected("queue");
  return s;
}

Status HandRendererService::frameCount(int n) const {
  if (n == 0)
    return Status(StatusCode::INVALID_ARGUMENT,
                  "frames is empty, expected 1 .. " + std::to_string(opt_.maxFrames) + " frames");
  if (n > opt_.maxFrames)
    return Status(StatusCode::RESOURCE_EXHAUSTED,
                  "frames has " + std::to_string(n) +
                      " entries, more than the server's max frames per sequence " +
                      std::to_string(opt_.maxFrames));
  return Status::OK;
}

Status HandRendererService::ListAvatars(grpc::ServerContext* ctx, const pb::ListAvatarsRequest*,
                                        pb::ListAvatarsResponse* r) {
  return counted("ListAvatars", asTenant(*tokens_, ctx, [&](const Tenant&) {
                   for (auto& n : reg_->names())
                     avatarInfo(
                         n, r->add_avatars());  // an avatar removed meanwhile stays a bare entry
                   return Status::OK;
                 }));
}

Status HandRendererService::GetAvatar(grpc::ServerContext* ctx, const pb::GetAvatarRequest* q,
                                      pb::AvatarInfo* info) {
  return counted("GetAvatar", asTenant(*tokens_, ctx,
                                       [&](const Tenant&) { return avatarInfo(q->name(), info); }));
}

Status HandRendererService::avatarInfo(const std::string& name, pb::AvatarInfo* info) {
  auto a = reg_->get(name);
  if (!a) return notFound(name);
  info->set_name(name);
  info->set_side(sideName(a->cfg.side));
  info->set_vertices(uint32_t(a->numVertices()));
  info->set_joints(21);
  info->set_source(a->source.meta("source"));
  for (const char* o : {"rgba", "albedo", "illum", "depth", "normal", "occupancy"})
    info->add_outputs(o);
  try {
    auto fs = cache_.get(*a, FrameInput{});  // the rest pose, built once per avatar
    NeuralCamera cam;
    Vec3f th;
    autoFrame(*fs, 256, 0.5f * a->cfg.scale, &cam, &th);
    api::writeCamera(cam.K, 256, 256, info->mutable_default_camera());
  } catch (const hvr::Error&) {  // an avatar whose rest pose cannot be framed has no default camera
  }
  return Status::OK;
}

Status HandRendererService::CreateAppearance(grpc::ServerContext* ctx,
                                             const pb::CreateAppearanceRequest* q,
                                             pb::Appearance* a) {
  return counted("CreateAppearance", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   if (!reg_->get(q->avatar())) return notFound(q->avatar());
                   std::string e = api::validateEdit(q->edit(), "edit");
                   if (!e.empty()) return Status(StatusCode::INVALID_ARGUMENT, e);
                   return apps_.create(q->avatar(), q->edit(), t, a);
                 }));
}

Status HandRendererService::GetAppearance(grpc::ServerContext* ctx,
                                          const pb::GetAppearanceRequest* q, pb::Appearance* a) {
  return counted("GetAppearance", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   return apps_.get(q->id(), t, a);
                 }));
}

Status HandRendererService::ListAppearances(grpc::ServerContext* ctx,
                                            const pb::ListAppearancesRequest* q,
                                            pb::ListAppearancesResponse* r) {
  return counted("ListAppearances", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   apps_.list(t, q->avatar(), r);
                   return Status::OK;
                 }));
}

Status HandRendererService::DeleteAppearance(grpc::ServerContext* ctx,
                                             const pb::DeleteAppearanceRequest* q,
                                             pb::DeleteAppearanceResponse*) {
  return counted("DeleteAppearance", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   return apps_.remove(q->id(), t);
                 }));
}

}  // namespace hvr::server
