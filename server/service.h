// gRPC service glue: request validation -> core render parameters, admission control, chunked
// streaming, appearances, the avatar registry (reload keeps the old avatar when a new file is broken).
#pragma once
#include <grpcpp/grpcpp.h>

#include <atomic>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <shared_mutex>
#include <string>
#include <vector>

#include "core/avatar.h"
#include "core/frame_cache.h"
#include "core/image_io.h"
#include "core/neural_render.h"
#include "hvr/v1/hvr.grpc.pb.h"

namespace hvr::server {

struct ServerOptions {
  std::string avatarsDir;       // *.avatar.safetensors (name = file name without the suffix)
  int maxConcurrent = 2;        // renders in flight; more are RESOURCE_EXHAUSTED
  int threadsPerRender = 0;     // 0 = all cores
  int maxImageSide = 2048;
  int maxFrames = 1000;         // per RenderSequence
  double defaultDeadlineS = 300;  // applied when the client sets none
  size_t frameCache = 16;
  bool quiet = false;           // no per-request log lines
};

class AvatarRegistry {
 public:
  struct Report {
    std::vector<std::string> loaded, refused;  // refused: "file: reason"
  };
  // (Re)loads every *.avatar.safetensors of `dir`; a file that fails to load keeps the avatar it
  // would replace. Avatars whose file disappeared are dropped.
  Report reload(const std::string& dir);
  void add(const std::string& name, std::shared_ptr<const Avatar> a);
  std::shared_ptr<const Avatar> get(const std::string& name) const;
  std::vector<std::string> names() const;

 private:
  mutable std::shared_mutex mu_;
  std::map<std::string, std::shared_ptr<const Avatar>> avatars_;
  std::set<std::string> fromDir_;
};

// Resolved, validated request (everything the core needs).
struct ResolvedFrame {
  FrameInput input;
  NeuralRenderParams params;
  bool autoFrame = true;
  int size = 256;
  float distance = 0.5f;
};

class HandRendererService final : public hvr::v1::HandRenderer::Service {
 public:
  HandRendererService(ServerOptions opt, std::shared_ptr<AvatarRegistry> reg);

  grpc::Status ListAvatars(grpc::ServerContext*, const hvr::v1::ListAvatarsRequest*, hvr::v1::ListAvatarsResponse*) override;
  grpc::Status GetAvatar(grpc::ServerContext*, const hvr::v1::GetAvatarRequest*, hvr::v1::AvatarInfo*) override;
  grpc::Status Render(grpc::ServerContext*, const hvr::v1::RenderRequest*, grpc::ServerWriter<hvr::v1::FrameChunk>*) override;
  grpc::Status RenderSequence(grpc::ServerContext*, const hvr::v1::RenderSequenceRequest*,
                              grpc::ServerWriter<hvr::v1::FrameChunk>*) override;
  grpc::Status RenderLive(grpc::ServerContext*, grpc::ServerReaderWriter<hvr::v1::FrameChunk, hvr::v1::LiveRequest>*) override;
  grpc::Status CreateAppearance(grpc::ServerContext*, const hvr::v1::CreateAppearanceRequest*, hvr::v1::Appearance*) override;
  grpc::Status GetAppearance(grpc::ServerContext*, const hvr::v1::GetAppearanceRequest*, hvr::v1::Appearance*) override;
  grpc::Status ListAppearances(grpc::ServerContext*, const hvr::v1::ListAppearancesRequest*, hvr::v1::ListAppearancesResponse*) override;
  grpc::Status DeleteAppearance(grpc::ServerContext*, const hvr::v1::DeleteAppearanceRequest*, hvr::v1::DeleteAppearanceResponse*) override;

  AvatarRegistry& registry() { return *reg_; }
  // Stops accepting new renders (UNAVAILABLE) for a graceful shutdown.
  void drain() { draining_ = true; }
  int inFlight() const { return inflight_; }

 private:
  struct Admission;
  grpc::Status admit(std::unique_ptr<Admission>* a);
  grpc::Status resolve(const hvr::v1::Frame& f, const hvr::v1::RenderOptions& o, const std::string& avatarName, const Avatar& av,
                       const std::string& field, ResolvedFrame* out);
  grpc::Status renderFrame(grpc::ServerContext* ctx, const Avatar& av, const ResolvedFrame& rf, const hvr::v1::RenderOptions& o,
                           uint32_t index, hvr::v1::FrameHeader* header, std::vector<uint8_t>* bytes);
  template <typename W>
  bool stream(W* w, const hvr::v1::FrameHeader& h, const std::vector<uint8_t>& bytes, uint32_t chunk);
  void log(const std::string& rpc, const std::string& avatar, const std::string& detail, double ms, int64_t samples, const grpc::Status& s);

  ServerOptions opt_;
  std::shared_ptr<AvatarRegistry> reg_;
  FrameCache cache_;
  std::atomic<int> inflight_{0};
  std::atomic<bool> draining_{false};
  std::atomic<uint64_t> requestId_{0};
  std::mutex appMu_;
  std::map<std::string, hvr::v1::Appearance> apps_;
  uint64_t nextApp_ = 1;
};

// Encodes a rendered image for the wire: layer subset, half conversion, EXR compression or PNG.
std::vector<uint8_t> encodeOutput(const Image& img, const hvr::v1::Output& out, std::vector<std::string>* channels);

}  // namespace hvr::server
