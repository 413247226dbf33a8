#include "server/service.h"

#include <tbb/task_arena.h>

#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <filesystem>
#include <random>
#include <thread>
#include <type_traits>

#include <nlohmann/json.hpp>

#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/geometry/camera.h"
#include "core/render/frame_state.h"
#include "core/render/mesh_export.h"
#include "proto/edit.h"

namespace hvr::server {

using grpc::Status;
using grpc::StatusCode;
namespace pb = hvr::v1;
using Clock = std::chrono::steady_clock;

namespace {
using api::finiteAll;
using api::fmtRange;
}  // namespace

// ---------------------------------------------------------------------------------------------
AvatarRegistry::Report AvatarRegistry::reload(const std::string& dir) {
  Report rep;
  std::map<std::string, std::shared_ptr<const Avatar>> next;
  {
    std::shared_lock lock(mu_);
    next = avatars_;
  }
  std::map<std::string, bool> seen;
  std::map<std::string, std::pair<uintmax_t, int64_t>> newStamps;
  std::error_code ec;
  if (!dir.empty() && std::filesystem::is_directory(dir, ec)) {
    for (auto& e : std::filesystem::directory_iterator(dir, ec)) {
      const std::string file = e.path().filename().string();
      const std::string name = avatarNameFromPath(file);
      if (name.empty()) continue;
      seen[name] = true;
      // Unchanged files (same size and modification time) keep their loaded avatar: a reload storm
      // costs a stat per file, not a parse and a new copy of every network.
      std::error_code se;
      const auto stamp =
          std::make_pair(std::filesystem::file_size(e.path(), se),
                         std::filesystem::last_write_time(e.path(), se).time_since_epoch().count());
      {
        std::shared_lock lock(mu_);
        auto st = stamps_.find(name);
        if (!se && st != stamps_.end() && st->second == stamp && next.count(name)) {
          rep.unchanged.push_back(name);
          continue;
        }
      }
      try {
        auto a = std::make_shared<Avatar>(Avatar::load(e.path().string()));
        a->cfg.name = name;
        next[name] = a;
        rep.loaded.push_back(name);
        if (!se) newStamps[name] = stamp;
        if (!a->source.digestVerified) rep.unverified.push_back(file);
      } catch (const std::exception& ex) {
        rep.refused.push_back(file + ": " +
                              ex.what());  // the previous avatar of that name keeps serving
      }
    }
  }
  std::unique_lock lock(mu_);
  for (auto& n : fromDir_)
    if (!seen.count(n)) next.erase(n);  // the file was removed
  fromDir_.clear();
  for (auto& [n, v] : seen) fromDir_.insert(n);
  for (auto& [n, st] : newStamps) stamps_[n] = st;
  for (auto it = stamps_.begin(); it != stamps_.end();)
    it = seen.count(it->first) ? std::next(it) : stamps_.erase(it);
  avatars_.swap(next);
  return rep;
}

void AvatarRegistry::add(const std::string& name, std::shared_ptr<const Avatar> a) {
  std::unique_lock lock(mu_);
  avatars_[name] = std::move(a);
}

std::shared_ptr<const Avatar> AvatarRegistry::get(const std::string& name) const {
  std::shared_lock lock(mu_);
  auto it = avatars_.find(name);
  return it == avatars_.end() ? nullptr : it->second;
}

std::vector<std::string> AvatarRegistry::names() const {
  std::shared_lock lock(mu_);
  std::vector<std::string> n;
  for (auto& [k, v] : avatars_) n.push_back(k);
  return n;
}

// ---------------------------------------------------------------------------------------------
// ---------------------------------------------------------------------------------------------
// One call's log record: one structured line at the end (key=value, client values escaped and cut).
struct HandRendererService::Call {
  Call(uint64_t i, std::string r, std::string p, std::string a)
      : id(i), rpc(std::move(r)), peer(std::move(p)), avatar(std::move(a)) {}
  uint64_t id = 0;
  std::string rpc, peer, avatar;
  std::vector<std::pair<std::string, std::string>> fields;  // extra key=value (values already safe)
  Clock::time_point t0 = Clock::now();
  int64_t samples = 0;
  double queueMs = 0;
};

namespace {
// Counts open streaming calls; `ok` is false when the cap was reached (the count is then not
// taken).
struct StreamSlot {
  std::atomic<int>* n;
  bool ok;
  StreamSlot(std::atomic<int>* c, int max) : n(c) {
    ok = ++*n <= max;
    if (!ok) --*n;
  }
  ~StreamSlot() {
    if (ok) --*n;
  }
};

Status streamsExhausted(int max) {
  return Status(
      StatusCode::RESOURCE_EXHAUSTED,
      "server busy: " + std::to_string(max) + " streaming calls open (max streams); retry later");
}

// The client's key for fair queueing: its connection (address and port).
std::string clientKey(grpc::ServerContext* ctx) { return ctx->peer(); }

// Runs a handler body; nothing escapes: out of memory is RESOURCE_EXHAUSTED, any other exception
// INTERNAL.
template <typename F>
Status guarded(F&& f) {
  try {
    return f();
  } catch (const std::bad_alloc&) {
    return Status(StatusCode::RESOURCE_EXHAUSTED,
                  "out of memory on the server; retry with a smaller request");
  } catch (const std::exception& e) {
    return Status(StatusCode::INTERNAL, "internal error: " + api::echo(e.what()));
  } catch (...) {
    return Status(StatusCode::INTERNAL, "internal error (unknown exception)");
  }
}

// A handler body run for the caller's tenant (UNAUTHENTICATED before any work when tokens are on).
template <typename F>
Status asTenant(const TokenStore& tokens, grpc::ServerContext* ctx, F&& f) {
  return guarded([&] {
    Tenant t;
    if (Status e = tokens.authenticate(ctx, &t); !e.ok()) return e;
    return f(t);
  });
}

// hvr::Error is the input's fault (a message naming the field); anything else is the server's.
Status fromException(const char* stage) {
  try {
    throw;
  } catch (const hvr::Error& e) {
    return Status(StatusCode::INVALID_ARGUMENT, std::string(stage) + ": " + e.what());
  } catch (const std::bad_alloc&) {
    return Status(
        StatusCode::RESOURCE_EXHAUSTED,
        std::string(stage) + ": out of memory on the server; retry with a smaller request");
  } catch (const std::exception& e) {
    return Status(StatusCode::INTERNAL,
                  std::string(stage) + ": internal error: " + api::echo(e.what()));
  }
}

std::string randomId() {
  static std::mutex mu;
  static std::random_device rd;
  std::lock_guard<std::mutex> lock(mu);
  char buf[40];
  std::snprintf(buf, sizeof buf, "app-%08x%08x%08x%08x", rd(), rd(), rd(), rd());
  return buf;
}
}  // namespace

HandRendererService::HandRendererService(ServerOptions opt, std::shared_ptr<AvatarRegistry> reg,
                                         std::shared_ptr<const TokenStore> tokens)
    : opt_(std::move(opt)),
      reg_(std::move(reg)),
      cache_(opt_.frameCache),
      queue_(AdmissionQueue::Options{opt_.maxConcurrent, opt_.maxQueued, opt_.queueTimeoutS}),
      tokens_(tokens ? std::move(tokens) : std::make_shared<const TokenStore>()) {}

Status HandRendererService::authenticate(grpc::ServerContext* ctx, Tenant* t, Call& call) const {
  Status s = tokens_->authenticate(ctx, t);
  if (s.ok() && !t->name.empty()) call.fields.push_back({"tenant", t->name});
  return s;
}

Status HandRendererService::findAppearance(const std::string& id, const Tenant& t,
                                           const pb::Appearance** out) const {
  auto it = apps_.find(id);
  if (it == apps_.end())
    return Status(StatusCode::NOT_FOUND, "appearance " + api::echo(id) + " not found");
  if (it->second.owner != t.name)
    return Status(StatusCode::PERMISSION_DENIED,
                  "appearance " + api::echo(id) + " belongs to another tenant");
  *out = &it->second.a;
  return Status::OK;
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
    std::lock_guard<std::mutex> lock(appMu_);
    const pb::Appearance* app = nullptr;
    if (Status e = findAppearance(id, tenant, &app); !e.ok()) return e;
    *out = *app;
    return Status::OK;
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

Status HandRendererService::renderFrame(grpc::ServerContext* ctx, const Tenant& tenant,
                                        const Avatar& av, const ResolvedFrame& rfIn,
                                        const pb::RenderOptions& o, uint32_t index,
                                        Clock::time_point callEnd, pb::FrameHeader* h,
                                        std::vector<uint8_t>* bytes) {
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
    fs = api::frameStateFor(av, rf, &cache_);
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

namespace {

// Streams bytes as Chunk messages of at most `chunk` bytes (0 = 1 MiB; at least one chunk, also for
// no bytes): the header on the first, offsets, `last` on the last; a frame's chunks carry its
// index.
template <typename Chunk, typename W, typename Header, typename Bytes>
bool writeChunks(W* w, const Header& h, const Bytes& bytes, uint32_t chunk) {
  if (chunk == 0) chunk = 1u << 20;
  size_t off = 0;
  do {
    Chunk c;
    if (off == 0) *c.mutable_header() = h;
    if constexpr (std::is_same_v<Chunk, pb::FrameChunk>) c.set_index(h.index());
    const size_t n = std::min<size_t>(chunk, bytes.size() - off);
    c.set_offset(off);
    c.set_data(bytes.data() + off, n);
    off += n;
    c.set_last(off >= bytes.size());
    if (!w->Write(c)) return false;
  } while (off < bytes.size());
  return true;
}

}  // namespace

template <typename W>
bool HandRendererService::stream(W* w, const pb::FrameHeader& h, const std::vector<uint8_t>& bytes,
                                 uint32_t chunk) {
  return writeChunks<pb::FrameChunk>(w, h, bytes, chunk);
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
    auto* c = info->mutable_default_camera();
    c->set_fx(cam.K(0, 0));
    c->set_fy(cam.K(1, 1));
    c->set_cx(cam.K(0, 2));
    c->set_cy(cam.K(1, 2));
    c->set_width(256);
    c->set_height(256);
  } catch (const hvr::Error&) {  // an avatar whose rest pose cannot be framed has no default camera
  }
  return Status::OK;
}

Status HandRendererService::Render(grpc::ServerContext* ctx, const pb::RenderRequest* q,
                                   grpc::ServerWriter<pb::FrameChunk>* w) {
  Call call{++requestId_, "Render", ctx->peer(), q->avatar()};
  ctx->AddInitialMetadata("hvr-request-id", std::to_string(call.id));
  Status s = guarded([&]() -> Status {
    Tenant tenant;
    if (Status e = authenticate(ctx, &tenant, call); !e.ok()) return e;
    if (draining_)
      return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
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
  log(call, s);
  return s;
}

Status HandRendererService::RenderSequence(grpc::ServerContext* ctx,
                                           const pb::RenderSequenceRequest* q,
                                           grpc::ServerWriter<pb::FrameChunk>* w) {
  Call call{++requestId_, "RenderSequence", ctx->peer(), q->avatar()};
  ctx->AddInitialMetadata("hvr-request-id", std::to_string(call.id));
  call.fields.push_back({"frames", std::to_string(q->frames_size())});
  Status s = guarded([&]() -> Status {
    Tenant tenant;
    if (Status e = authenticate(ctx, &tenant, call); !e.ok()) return e;
    if (draining_)
      return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
    StreamSlot slot(&streams_, opt_.maxStreams);
    if (!slot.ok) {
      metrics_.rejected("streams");
      return streamsExhausted(opt_.maxStreams);
    }
    const auto callEnd =
        callDeadline(ctx, opt_.defaultDeadlineS);  // the whole sequence, not each frame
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
  log(call, s);
  return s;
}

// RenderLive: the handler reads the first pose itself (the watchdog bounds the wait), validates it
// and returns its real status when it is bad; then a reader thread keeps only the newest pose while
// frames render, each taking a render slot only while it renders. Later bad poses and the reasons
// for closing (idle, call too long) are reported in a frame header (error_code / error_message).
Status HandRendererService::RenderLive(
    grpc::ServerContext* ctx, grpc::ServerReaderWriter<pb::FrameChunk, pb::LiveRequest>* rw) {
  Call call{++requestId_, "RenderLive", ctx->peer(), ""};
  ctx->AddInitialMetadata("hvr-request-id", std::to_string(call.id));
  uint32_t index = 0;
  Status s = guarded([&]() -> Status {
    Tenant tenant;
    if (Status e = authenticate(ctx, &tenant, call); !e.ok()) return e;
    if (draining_)
      return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
    StreamSlot slot(&streams_, opt_.maxStreams);
    if (!slot.ok) {
      metrics_.rejected("streams");
      return streamsExhausted(opt_.maxStreams);
    }
    const auto idle = std::chrono::milliseconds(int64_t(opt_.streamIdleS * 1000));
    const auto callEnd = callDeadline(ctx, opt_.maxCallS);
    auto watch = watchdog_.watch(ctx, Clock::now() + idle, callEnd);
    pb::LiveRequest first;
    if (!rw->Read(&first)) {
      if (watch->fired())
        return Status(StatusCode::DEADLINE_EXCEEDED,
                      "RenderLive: no pose within the idle timeout of " +
                          std::to_string(int(opt_.streamIdleS)) + " s");
      return Status(StatusCode::INVALID_ARGUMENT,
                    "RenderLive: the stream ended before the first pose");
    }
    watch->extend(
        callEnd);  // from here the loop below keeps the idle time (and can say why it closes)
    const pb::RenderRequest base = first.render();
    call.avatar = base.avatar();
    auto av = reg_->get(base.avatar());
    if (!av) return notFound(base.avatar());
    const uint32_t previewScale = first.preview_scale();
    if (previewScale > 8)
      return Status(StatusCode::INVALID_ARGUMENT, fmtRange("preview_scale", previewScale, 0, 8));
    {
      ResolvedFrame rf;
      if (Status e = resolve(base.frame(), base.options(), base.avatar(), *av, tenant,
                             "render.frame", &rf);
          !e.ok())
        return e;
    }
    // Reader: keeps only the newest pose; the ids it overwrote are reported as skipped.
    std::mutex mu;
    std::condition_variable cv;
    bool have = true, done = false;
    pb::LiveRequest latest = first;
    std::vector<uint64_t> skipped;
    Clock::time_point lastPose = Clock::now();
    std::thread reader([&] {
      pb::LiveRequest r;
      while (rw->Read(&r)) {
        std::lock_guard<std::mutex> lock(mu);
        if (have) skipped.push_back(latest.pose_id());
        latest = std::move(r);
        have = true;
        lastPose = Clock::now();
        cv.notify_one();
      }
      std::lock_guard<std::mutex> lock(mu);
      done = true;
      cv.notify_one();
    });
    Status result = Status::OK;
    bool closing = false;  // the stream must end: the client left or cannot be written to
    // A frame that carries only an error for this pose (or the reason the server closes the
    // stream).
    auto sendError = [&](uint64_t poseId, const std::vector<uint64_t>& sk, const Status& e) {
      pb::FrameHeader h;
      h.set_index(index++);
      h.set_pose_id(poseId);
      for (uint64_t id : sk) h.add_skipped_pose_ids(id);
      h.set_error_code(int(e.error_code()));
      h.set_error_message(e.error_message());
      if (!stream(rw, h, {}, 0)) closing = true;
    };
    while (!closing) {
      pb::LiveRequest cur;
      std::vector<uint64_t> sk;
      {
        std::unique_lock<std::mutex> lock(mu);
        while (!have && !done && !ctx->IsCancelled() && !draining_) {
          if (Clock::now() - lastPose >= idle) break;
          cv.wait_until(lock,
                        std::min(lastPose + idle, Clock::now() + std::chrono::milliseconds(200)));
        }
        if (!have && draining_ && !done &&
            !ctx->IsCancelled()) {  // shutting down: say so, then close
          result = Status(StatusCode::UNAVAILABLE,
                          "server is shutting down; reconnect to another replica");
          const uint64_t lastId = latest.pose_id();
          lock.unlock();
          sendError(lastId, {}, result);
          break;
        }
        if (!have) {
          if (!done && !ctx->IsCancelled()) {  // idle: say so, then close
            result = Status(StatusCode::DEADLINE_EXCEEDED,
                            "RenderLive: no new pose for " + std::to_string(int(opt_.streamIdleS)) +
                                " s (the server's stream idle timeout); closing");
            const uint64_t lastId = latest.pose_id();
            lock.unlock();
            sendError(lastId, {}, result);
          } else if (watch->fired()) {
            result = Status(StatusCode::DEADLINE_EXCEEDED,
                            "RenderLive: the call exceeded its deadline (at most " +
                                std::to_string(int(opt_.maxCallS)) + " s)");
          }
          break;
        }
        cur = latest;
        have = false;
        sk.swap(skipped);
      }
      if (draining_) {  // say so and end; the client reconnects to another replica
        result = Status(StatusCode::UNAVAILABLE,
                        "server is shutting down; reconnect to another replica");
        sendError(cur.pose_id(), sk, result);
        break;
      }
      const pb::Frame& fr = cur.render().has_frame() ? cur.render().frame() : base.frame();
      ResolvedFrame rf;
      if (Status e = resolve(fr, base.options(), base.avatar(), *av, tenant, "render.frame", &rf);
          !e.ok()) {
        sendError(cur.pose_id(), sk, e);  // this pose only; the stream goes on
        continue;
      }
      // Renders one frame of this pose and streams it with the pose id and the poses skipped before
      // it.
      auto send = [&](const ResolvedFrame& f, bool preview) -> bool {
        pb::FrameHeader h;
        std::vector<uint8_t> bytes;
        Status e = renderFrame(ctx, tenant, *av, f, base.options(), index, callEnd, &h, &bytes);
        call.queueMs += h.queue_ms();
        if (!e.ok()) {
          if (ctx->IsCancelled()) {
            closing = true;
            if (watch->fired())
              result = Status(StatusCode::DEADLINE_EXCEEDED,
                              "RenderLive: the call exceeded its deadline");
            return false;
          }
          if (e.error_code() == StatusCode::DEADLINE_EXCEEDED ||
              e.error_code() == StatusCode::UNAVAILABLE) {
            result = e;
            closing = true;
          }
          sendError(cur.pose_id(), sk, e);
          return false;
        }
        ++index;
        h.set_pose_id(cur.pose_id());
        h.set_preview(preview);
        for (uint64_t id : sk) h.add_skipped_pose_ids(id);
        call.samples += h.samples();
        if (!stream(rw, h, bytes, base.options().output().chunk_bytes())) closing = true;
        return !closing;
      };
      if (previewScale > 1) {
        // The cheap frame first (the pose's frame state is cached for the full one).
        ResolvedFrame pv = rf;
        const int ps = int(previewScale);
        if (pv.autoFrame)
          pv.size = std::max(8, (pv.size + ps - 1) / ps);
        else {
          NeuralCamera& c = pv.params.cam;
          c.K(0, 0) /= float(ps);
          c.K(1, 1) /= float(ps);
          c.K(0, 2) = (c.K(0, 2) + 0.5f) / float(ps) - 0.5f;  // pixel centres stay on the same rays
          c.K(1, 2) = (c.K(1, 2) + 0.5f) / float(ps) - 0.5f;
          c.width = std::max(1, (c.width + ps - 1) / ps);
          c.height = std::max(1, (c.height + ps - 1) / ps);
        }
        if (!send(pv, true)) continue;
        sk.clear();  // reported with the preview
        bool newer = false;
        {
          std::lock_guard<std::mutex> lock(mu);
          newer = have;
        }
        if (newer) continue;  // the newest pose's preview comes before this one's full frame
      }
      send(rf, false);
    }
    const bool clientCancelled = ctx->IsCancelled() && !watch->fired();
    {
      std::lock_guard<std::mutex> lock(mu);
      if (!done) ctx->TryCancel();  // unblocks the reader; the client has been told why in a frame
    }
    reader.join();
    if (result.ok() && clientCancelled) result = Status(StatusCode::CANCELLED, "client went away");
    return result;
  });
  call.fields.push_back({"frames", std::to_string(index)});
  log(call, s);
  return s;
}

Status HandRendererService::CreateAppearance(grpc::ServerContext* ctx,
                                             const pb::CreateAppearanceRequest* q,
                                             pb::Appearance* a) {
  return counted(
      "CreateAppearance", asTenant(*tokens_, ctx, [&](const Tenant& t) {
        if (!reg_->get(q->avatar())) return notFound(q->avatar());
        std::string e = api::validateEdit(q->edit(), "edit");
        if (!e.empty()) return Status(StatusCode::INVALID_ARGUMENT, e);
        std::lock_guard<std::mutex> lock(appMu_);
        if (int(apps_.size()) >= opt_.maxAppearances)
          return Status(
              StatusCode::RESOURCE_EXHAUSTED,
              "the server stores " + std::to_string(apps_.size()) +
                  " appearances, its max appearances; delete some (DeleteAppearance) first");
        if (t.maxAppearances > 0) {
          int own = 0;
          for (auto& [id, x] : apps_) own += x.owner == t.name;
          if (own >= t.maxAppearances)
            return Status(StatusCode::RESOURCE_EXHAUSTED,
                          "tenant " + api::echo(t.name) + " stores " + std::to_string(own) +
                              " appearances, its max_appearances; delete some first");
        }
        std::string id = randomId();  // unguessable: 128 random bits
        while (apps_.count(id)) id = randomId();
        a->set_id(id);
        a->set_avatar(q->avatar());
        *a->mutable_edit() = q->edit();
        apps_[id] = StoredAppearance{*a, t.name};
        return Status::OK;
      }));
}

Status HandRendererService::GetAppearance(grpc::ServerContext* ctx,
                                          const pb::GetAppearanceRequest* q, pb::Appearance* a) {
  return counted("GetAppearance", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   std::lock_guard<std::mutex> lock(appMu_);
                   const pb::Appearance* app = nullptr;
                   if (Status e = findAppearance(q->id(), t, &app); !e.ok()) return e;
                   *a = *app;
                   return Status::OK;
                 }));
}

Status HandRendererService::ListAppearances(grpc::ServerContext* ctx,
                                            const pb::ListAppearancesRequest* q,
                                            pb::ListAppearancesResponse* r) {
  return counted("ListAppearances", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   std::lock_guard<std::mutex> lock(appMu_);
                   for (auto& [id, x] : apps_)
                     if (x.owner == t.name && (q->avatar().empty() || x.a.avatar() == q->avatar()))
                       *r->add_appearances() = x.a;
                   return Status::OK;
                 }));
}

Status HandRendererService::DeleteAppearance(grpc::ServerContext* ctx,
                                             const pb::DeleteAppearanceRequest* q,
                                             pb::DeleteAppearanceResponse*) {
  return counted("DeleteAppearance", asTenant(*tokens_, ctx, [&](const Tenant& t) {
                   std::lock_guard<std::mutex> lock(appMu_);
                   const pb::Appearance* app = nullptr;
                   if (Status e = findAppearance(q->id(), t, &app); !e.ok()) return e;
                   apps_.erase(q->id());
                   return Status::OK;
                 }));
}

Status HandRendererService::GetFraming(grpc::ServerContext* ctx, const pb::GetFramingRequest* q,
                                       pb::SharedFraming* out) {
  Call call{++requestId_, "GetFraming", ctx->peer(), q->avatar()};
  ctx->AddInitialMetadata("hvr-request-id", std::to_string(call.id));
  call.fields.push_back({"frames", std::to_string(q->frames_size())});
  Status s = guarded([&]() -> Status {
    Tenant tenant;
    if (Status e = authenticate(ctx, &tenant, call); !e.ok()) return e;
    if (draining_)
      return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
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
  log(call, s);
  return s;
}

Status HandRendererService::ExportMesh(grpc::ServerContext* ctx, const pb::ExportMeshRequest* q,
                                       grpc::ServerWriter<pb::MeshChunk>* w) {
  Call call{++requestId_, "ExportMesh", ctx->peer(), q->avatar()};
  ctx->AddInitialMetadata("hvr-request-id", std::to_string(call.id));
  Status s = guarded([&]() -> Status {
    Tenant tenant;
    if (Status e = authenticate(ctx, &tenant, call); !e.ok()) return e;
    if (draining_)
      return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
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
  log(call, s);
  return s;
}

}  // namespace hvr::server
