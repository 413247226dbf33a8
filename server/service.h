// hvr-server's gRPC service (hvr.v1.HandRenderer). The handlers are in two files: service.cpp
// (avatars, appearances, the checks and the call log shared by every handler) and render_rpcs.cpp
// (Render, RenderSequence, RenderLive, GetFraming, ExportMesh: admission, rendering, chunked
// streaming). What they share is server/handler.h; the avatars are server/registry.h's, the stored
// appearances server/appearance_store.h's.
#pragma once
#include <grpcpp/grpcpp.h>

#include <atomic>
#include <chrono>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <shared_mutex>
#include <string>
#include <vector>

#include "core/avatar/avatar.h"
#include "core/image/image_io.h"
#include "core/render/frame_cache.h"
#include "core/render/mesh_export.h"
#include "core/render/neural_render.h"
#include "hvr/v1/hvr.grpc.pb.h"
#include "proto/request.h"
#include "server/admission.h"
#include "server/appearance_store.h"
#include "server/auth.h"
#include "server/metrics.h"
#include "server/registry.h"

namespace hvr::server {

struct ServerOptions {
  std::string avatarsDir;  // *.avatar.safetensors (name = file name without the suffix)
  int maxConcurrent = 2;   // frames being rendered at once (a slot per frame, never per stream)
  // Frames waiting for a slot (served round-robin across clients); more are RESOURCE_EXHAUSTED.
  int maxQueued = 64;
  double queueTimeoutS = 30;  // longest wait for a slot
  int threadsPerRender = 0;   // 0 = all cores
  int maxImageSide = 2048;
  int maxFrames = 1000;  // per RenderSequence
  // Whole-call deadline of Render / RenderSequence when the client sets none.
  double defaultDeadlineS = 300;
  int maxStreams = 16;        // RenderSequence + RenderLive calls open at once
  double streamIdleS = 30;    // RenderLive: longest wait for the first or the next pose
  double maxCallS = 3600;     // any call, whatever deadline the client set
  int maxAppearances = 1024;  // stored appearances (server-wide)
  size_t frameCache = 16;
  bool quiet = false;  // no per-request log lines
};

// A validated request (proto/request.h: the one resolution path of server and client).
using api::ResolvedFrame;

class HandRendererService final : public hvr::v1::HandRenderer::Service {
 public:
  // `tokens`: bearer-token authentication (null or never loaded: off, every call is the anonymous
  // tenant).
  HandRendererService(ServerOptions opt, std::shared_ptr<AvatarRegistry> reg,
                      std::shared_ptr<const TokenStore> tokens = nullptr);

  grpc::Status ListAvatars(grpc::ServerContext*, const hvr::v1::ListAvatarsRequest*,
                           hvr::v1::ListAvatarsResponse*) override;
  grpc::Status GetAvatar(grpc::ServerContext*, const hvr::v1::GetAvatarRequest*,
                         hvr::v1::AvatarInfo*) override;
  grpc::Status Render(grpc::ServerContext*, const hvr::v1::RenderRequest*,
                      grpc::ServerWriter<hvr::v1::FrameChunk>*) override;
  grpc::Status RenderSequence(grpc::ServerContext*, const hvr::v1::RenderSequenceRequest*,
                              grpc::ServerWriter<hvr::v1::FrameChunk>*) override;
  grpc::Status RenderLive(
      grpc::ServerContext*,
      grpc::ServerReaderWriter<hvr::v1::FrameChunk, hvr::v1::LiveRequest>*) override;
  grpc::Status CreateAppearance(grpc::ServerContext*, const hvr::v1::CreateAppearanceRequest*,
                                hvr::v1::Appearance*) override;
  grpc::Status GetAppearance(grpc::ServerContext*, const hvr::v1::GetAppearanceRequest*,
                             hvr::v1::Appearance*) override;
  grpc::Status ListAppearances(grpc::ServerContext*, const hvr::v1::ListAppearancesRequest*,
                               hvr::v1::ListAppearancesResponse*) override;
  grpc::Status DeleteAppearance(grpc::ServerContext*, const hvr::v1::DeleteAppearanceRequest*,
                                hvr::v1::DeleteAppearanceResponse*) override;
  grpc::Status ExportMesh(grpc::ServerContext*, const hvr::v1::ExportMeshRequest*,
                          grpc::ServerWriter<hvr::v1::MeshChunk>*) override;
  grpc::Status GetFraming(grpc::ServerContext*, const hvr::v1::GetFramingRequest*,
                          hvr::v1::SharedFraming*) override;

  AvatarRegistry& registry() { return *reg_; }
  // Validates a Render request and converts it to render parameters exactly as Render does, for the
  // anonymous tenant, without rendering or admission (the request fuzzer and tests use it).
  grpc::Status validate(const hvr::v1::RenderRequest& q, ResolvedFrame* out);
  // ExportMesh's checks, as the call makes them (the pose as for renders, under "request.pose"; the
  // resolution, level, format and chunk size), for the given tenant; no admission, no evaluation.
  // *avatar (when given): the avatar it was checked against.
  grpc::Status validateMesh(const hvr::v1::ExportMeshRequest& q, const Tenant& tenant,
                            ResolvedFrame* rf, MeshExportOptions* opt,
                            std::shared_ptr<const Avatar>* avatar = nullptr);
  // Graceful shutdown: new calls get UNAVAILABLE; calls already running (their queued frames too)
  // go on, except that RenderLive streams are told to reconnect elsewhere and end after their
  // current frame.
  void drain() { draining_ = true; }
  int inFlight() const { return queue_.inFlight(); }
  int queued() const { return queue_.queued(); }
  int openStreams() const { return streams_; }
  bool draining() const { return draining_; }
  // /metrics on the HTTP side port: the counters and the current gauges.
  std::string prometheus() const {
    return metrics_.prometheus(
        {inFlight(), queued(), openStreams(), int(reg_->names().size()), !draining_});
  }

 private:
  struct Call;
  using Clock = std::chrono::steady_clock;
  grpc::Status resolve(const hvr::v1::Frame& f, const hvr::v1::RenderOptions& o,
                       const std::string& avatarName, const Avatar& av, const Tenant& tenant,
                       const std::string& field, ResolvedFrame* out);
  // Waits for a slot (the tenant's or connection's fair-queue turn), renders, encodes. `callEnd`:
  // the call's soft deadline. `states`: where the pose's frame state comes from (null: the
  // server's shared cache; RenderLive passes its stream's own).
  grpc::Status renderFrame(grpc::ServerContext* ctx, const Tenant& tenant, const Avatar& av,
                           const ResolvedFrame& rf, const hvr::v1::RenderOptions& o, uint32_t index,
                           Clock::time_point callEnd, hvr::v1::FrameHeader* header,
                           std::vector<uint8_t>* bytes, FrameCache* states = nullptr);
  // A render slot (the tenant's or, without authentication, the connection's fair-queue turn) until
  // callEnd; RESOURCE_EXHAUSTED (counted) when the queue is full or the wait too long.
  grpc::Status acquireSlot(grpc::ServerContext* ctx, const Tenant& tenant,
                           Clock::time_point callEnd,
                           std::unique_ptr<AdmissionQueue::Ticket>* ticket);
  // RenderSequence's and GetFraming's frame count: 1 .. max frames.
  grpc::Status frameCount(int n) const;
  // The streaming and Render handlers: the tenant, also recorded in the call's log line.
  grpc::Status authenticate(grpc::ServerContext* ctx, Tenant* t, Call& call) const;
  template <typename W>
  bool stream(W* w, const hvr::v1::FrameHeader& h, const std::vector<uint8_t>& bytes,
              uint32_t chunk);
  // A rendering handler's frame: the call record (its request id in the initial metadata), the
  // tenant, UNAVAILABLE while draining, the exception guard, and one log line at the end. `body`
  // (Tenant&, Call&) -> Status does the work and may add fields to the call's log line.
  template <typename F>
  grpc::Status handled(grpc::ServerContext* ctx, const char* rpc, const std::string& avatar,
                       F&& body);
  grpc::Status notFound(const std::string& avatar) const;
  grpc::Status avatarInfo(const std::string& name, hvr::v1::AvatarInfo* info);
  Clock::time_point callDeadline(grpc::ServerContext* ctx, double defaultS) const;
  void log(const Call& c, const grpc::Status& s);
  // A unary call's status, counted in the metrics (the streaming and Render calls count in log()).
  grpc::Status counted(const char* rpc, grpc::Status s) {
    metrics_.call(rpc, int(s.error_code()));
    return s;
  }

  ServerOptions opt_;
  std::shared_ptr<AvatarRegistry> reg_;
  FrameCache cache_;
  AdmissionQueue queue_;
  Watchdog watchdog_;
  std::atomic<int> streams_{0};
  std::atomic<bool> draining_{false};
  std::atomic<uint64_t> requestId_{0};
  Metrics metrics_;
  std::shared_ptr<const TokenStore> tokens_;
  std::mutex tenantMu_;
  std::map<std::string, int> tenantFrames_;  // per tenant: frames queued or rendering
  AppearanceStore apps_;
};

}  // namespace hvr::server
