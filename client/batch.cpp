// The batch system: a job's items rendered over servers (round robin, retries) and the local
// renderer, with resumable, sharded manifests (docs/batch.md). The gRPC helpers it shares with the
// commands are in client/remote_internal.h.
#include <grpcpp/grpcpp.h>
#include <zlib.h>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <mutex>
#include <optional>
#include <set>
#include <sstream>
#include <thread>
#include "client/batch_job.h"
#include "client/commands.h"
#include "client/progress.h"
#include "client/remote.h"
#include "client/remote_internal.h"
#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/data/interhand.h"
#include "core/geometry/camera.h"
#include "core/hand/pose.h"
#include "core/render/frame_cache.h"
#include "core/render/mesh_export.h"
#include "core/render/neural_render.h"
#include "hvr/v1/hvr.grpc.pb.h"
#include "proto/edit.h"
#include "proto/request.h"
#include "proto/status.h"

namespace hvr::client {

namespace pb = hvr::v1;
using Clock = std::chrono::steady_clock;
using namespace detail;

// ---------------------------------------------------------------------------------------------
// Batch jobs.
namespace {

struct JobFrame {
  size_t index, pose, camera, appearance;  // pose = item index
};

uint32_t crcOf(const std::vector<uint8_t>& b) {
  return uint32_t(crc32(0, b.data(), uInt(b.size())));
}

// A job item's frame as every server (and the local renderer) gets it.
pb::Frame itemFrame(const BatchItem& it, int size) {
  pb::Frame fr;
  for (int i = 0; i < 45; ++i) fr.mutable_pose()->add_hand_pose(it.pose45[i]);
  for (int i = 0; i < 3; ++i) fr.mutable_pose()->add_global_orient(it.root[i]);
  for (int i = 0; i < 3; ++i) fr.mutable_pose()->add_transl(it.transl[i]);
  if (it.translOrigin != TranslOrigin::Mano)
    fr.mutable_pose()->set_transl_origin(translOriginName(it.translOrigin));
  if (it.side == Side::Left) fr.mutable_pose()->set_side("left");
  if (it.camera) api::writeCamera(it.K, it.width, it.height, fr.mutable_camera(), &it.R, &it.t);
  if (it.box) {
    for (int i = 0; i < 3; ++i) fr.add_ray_box(it.box->first[i]);
    for (int i = 0; i < 3; ++i) fr.add_ray_box(it.box->second[i]);
  }
  fr.set_size(uint32_t(size));
  return fr;
}

// A call to the job's servers, round-robin from `first`; a busy or draining server is retried on
// the next one with exponential backoff.
template <typename Call>
void withRetry(const std::vector<std::string>& servers, size_t first, const std::string& what,
               Call&& call) {
  for (int attempt = 0;; ++attempt) {
    const size_t si = (first + size_t(attempt)) % servers.size();
    const grpc::Status st = call(si);
    if (st.ok()) return;
    const bool retry = st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED ||
                       st.error_code() == grpc::StatusCode::UNAVAILABLE;
    if (!retry || attempt >= 60) check(st, what + " on " + servers[si]);
    std::this_thread::sleep_for(
        std::chrono::milliseconds(std::min(2000, 20 << std::min(attempt, 7))));
  }
}

// poses per GetFraming call (and per local step): under any server's max frames
constexpr int kFramingChunk = 256;

// The job's one automatic framing for its frames without a camera (docs/batch.md, "framing"): over
// all of the job's such poses, whatever the shard, so that every shard and every resumed run frames
// alike. Against servers GetFraming computes it, kFramingChunk poses a call, the calls' bounds
// merged; locally the same functions run in process. None for "each" or when every frame has a
// camera.
std::optional<pb::SharedFraming> jobFraming(
    const BatchJob& job, const Avatar* local, FrameCache* cache,
    const std::vector<std::unique_ptr<pb::HandRenderer::Stub>>& stubs, bool quiet) {
  if (job.framing == "each") return std::nullopt;
  std::vector<const BatchItem*> autos;
  for (const BatchItem& it : job.items)
    if (!it.camera) {
      autos.push_back(&it);
      if (job.framing == "first") break;
    }
  if (autos.empty()) return std::nullopt;
  if (!quiet && autos.size() > size_t(kFramingChunk))
    std::fprintf(
        stderr, "hvr batch: framing %zu poses together (\"framing\": \"%s\"; a frame state each)\n",
        autos.size(), job.framing.c_str());
  const pb::Framing mode = job.framing == "first" ? pb::FRAMING_FIRST : pb::FRAMING_UNION;
  std::optional<pb::SharedFraming> all;
  for (size_t b = 0; b < autos.size(); b += size_t(kFramingChunk)) {
    const size_t e = std::min(autos.size(), b + size_t(kFramingChunk));
    const std::string what = "framing of poses " + autos[b]->source + " .. " + autos[e - 1]->source;
    pb::SharedFraming part;
    if (local) {
      std::vector<api::ResolvedFrame> rfs(e - b);
      for (size_t i = b; i < e; ++i)
        check(api::resolveFrame(itemFrame(*autos[i], job.size), pb::RenderOptions{}, job.avatar,
                                *local, api::RequestLimits{kMaxImageSide}, autos[i]->source,
                                nullptr, &rfs[i - b]),
              what);
      bool any = false;
      check(api::sharedFraming(*local, rfs, mode, cache, "poses", &part, &any), what);
    } else {
      pb::GetFramingRequest q;
      q.set_avatar(job.avatar);
      q.set_framing(mode);
      for (size_t i = b; i < e; ++i) *q.add_frames() = itemFrame(*autos[i], job.size);
      withRetry(job.servers, b / size_t(kFramingChunk), "GetFraming (" + what + ")",
                [&](size_t si) {
                  grpc::ClientContext ctx;
                  setDeadline(&ctx, job.deadline);
                  return stubs[si]->GetFraming(&ctx, q, &part);
                });
    }
    if (!all)
      all = part;
    else
      api::mergeFramings(part, &*all);
  }
  return all;
}

}  // namespace

int runBatch(const BatchOptions& o) {
  const BatchJob job = parseBatchJob(readTextFile(o.job, "job file"), o.job,
                                     std::filesystem::path(o.job).parent_path().string());
  const std::vector<BatchItem>& items = job.items;
  const std::vector<nlohmann::json>& apps = job.appearances;
  const std::vector<std::string>& servers = job.servers;
  const std::string& outDir = job.outDir;
  const pb::Output output = batchOutput(job);
  const bool occupancy =
      std::find(job.layers.begin(), job.layers.end(), "occupancy") != job.layers.end();
  // Shard.
  int shard = o.shard, shards = o.shards;
  if (shards <= 0) {
    const char* ci = std::getenv("JOB_COMPLETION_INDEX");
    const char* cc = std::getenv("JOB_COMPLETION_COUNT");
    shard = ci ? std::atoi(ci) : 0;
    shards = cc ? std::atoi(cc) : 1;
    if (ci && !cc) fail("JOB_COMPLETION_INDEX is set but JOB_COMPLETION_COUNT is not");
  }
  if (shards < 1 || shard < 0 || shard >= shards)
    fail("shard ", shard, "/", shards, " is invalid (expected 0 <= i < n)");
  std::vector<JobFrame> all, mine;
  for (size_t i = 0; i < items.size(); ++i)
    for (size_t ap = 0; ap < apps.size(); ++ap) all.push_back({all.size(), i, 0, ap});
  for (auto& f : all)
    if (int(f.index % size_t(shards)) == shard) mine.push_back(f);
  std::filesystem::create_directories(outDir);
  // The job this folder's frames belong to: written by the first run, checked by every resume.
  const std::string marker = outDir + "/.hvr-batch-job";
  std::string markerText;
  {
    const std::string fp = jobFingerprint(job);
    const std::vector<uint8_t> fb(fp.begin(), fp.end());
    const nlohmann::json mine = {
        {"fingerprint_crc32", crcOf(fb)}, {"fingerprint_bytes", fp.size()}, {"frames", all.size()}};
    std::error_code ec;
    if (std::filesystem::exists(marker, ec)) {
      nlohmann::json theirs;
      try {
        const std::vector<uint8_t> b = readFileBytes(marker);
        theirs = nlohmann::json::parse(b.begin(), b.end());
      } catch (const std::exception&) {
        fail(marker, " is damaged (expected the JSON hvr batch writes); remove it to render here");
      }
      if (theirs.value("fingerprint_crc32", nlohmann::json()) != mine["fingerprint_crc32"] ||
          theirs.value("fingerprint_bytes", nlohmann::json()) != mine["fingerprint_bytes"])
        fail("output_dir ", outDir, " holds the frames of another job (", marker, ": ",
             theirs.dump(), "; this job: ", mine.dump(),
             "); give this job its own output_dir, or empty that one to render it there");
    } else {
      markerText = mine.dump() + "\n";  // written once the renderers are up
    }
  }
  // Resume: frames whose file exists and matches a manifest line (size + crc32) are complete.
  std::map<std::string, std::pair<uint64_t, uint32_t>> done;
  for (auto& e : std::filesystem::directory_iterator(outDir)) {
    const std::string n = e.path().filename().string();
    if (n.rfind("manifest", 0) != 0 || e.path().extension() != ".jsonl") continue;
    std::ifstream mf(e.path());
    std::string line;
    while (std::getline(mf, line)) {
      try {
        auto j = nlohmann::json::parse(line);
        done[j["file"].get<std::string>()] = {j["bytes"].get<uint64_t>(),
                                              j["crc32"].get<uint32_t>()};
      } catch (...) {  // a line cut by a kill: that frame is redone
      }
    }
  }
  auto complete = [&](const std::string& file) {
    auto it = done.find(file);
    if (it == done.end()) return false;
    std::error_code ec;
    const std::string path = outDir + "/" + file;
    if (std::filesystem::file_size(path, ec) != it->second.first || ec) return false;
    return crcOf(readFileBytes(path)) == it->second.second;
  };
  std::vector<JobFrame> todo;
  for (auto& f : mine) {
    char name[64];
    std::snprintf(name, sizeof name, "frame_%06zu%s", f.index, job.extension().c_str());
    if (!complete(name)) todo.push_back(f);
  }
  const std::string manifest =
      outDir + "/manifest-" + std::to_string(shard) + "-of-" + std::to_string(shards) + ".jsonl";
  std::ofstream mout(manifest, std::ios::app);
  if (!o.quiet)
    std::fprintf(
        stderr,
        "hvr batch: %zu frames in the job, shard %d/%d has %zu, %zu already complete, %zu to "
        "render (%s)\n",
        all.size(), shard, shards, mine.size(), mine.size() - todo.size(), todo.size(),
        servers.empty() ? "local" : ("servers: " + std::to_string(servers.size())).c_str());
  // Renderers.
  std::unique_ptr<Avatar> local;
  std::unique_ptr<FrameCache> cache;
  std::vector<std::unique_ptr<pb::HandRenderer::Stub>> stubs;
  if (servers.empty()) {
    const std::string path = std::filesystem::exists(job.avatar)
                                 ? job.avatar
                                 : localAvatarPath(job.avatarGiven, "the job's \"avatar\"");
    local = std::make_unique<Avatar>(Avatar::load(path));
    cache = std::make_unique<FrameCache>(4);
  } else {
    for (auto& s : servers) stubs.push_back(stubFor(s));
  }
  const std::optional<pb::SharedFraming> framing =
      todo.empty() ? std::nullopt : jobFraming(job, local.get(), cache.get(), stubs, o.quiet);
  if (!markerText.empty()) writeFileAtomic(marker, markerText.data(), markerText.size());
  const auto t0 = Clock::now();
  size_t rendered = 0;
  std::optional<Progress> bar;
  if (!o.quiet) bar.emplace("hvr batch: frames", todo.size());
  for (size_t k = 0; k < todo.size(); ++k) {
    if (o.maxFrames >= 0 && int(rendered) >= o.maxFrames) break;
    const JobFrame& f = todo[k];
    RemoteRender rr;
    rr.sampling = job.sampling;
    rr.precision = job.precision;
    rr.samples = job.samples;
    rr.seed = job.seed;
    rr.size = job.size;
    rr.boneOccupancy = occupancy;
    const BatchItem& it = items[f.pose];
    pb::RenderRequest q;
    q.set_avatar(job.avatar);
    *q.mutable_frame() = itemFrame(it, job.size);
    if (framing) api::applyFraming(*framing, q.mutable_frame());
    *q.mutable_options() = makeOptions(rr);
    *q.mutable_options()->mutable_output() = output;
    fillEdit(apps[f.appearance], q.mutable_options()->mutable_edit());
    std::vector<uint8_t> bytes;
    if (!stubs.empty()) {
      // Client-side round-robin (offset by the shard).
      withRetry(servers, k + size_t(shard), "Render of frame " + std::to_string(f.index),
                [&](size_t si) {
                  grpc::ClientContext ctx;
                  setDeadline(&ctx, job.deadline);
                  auto rd = stubs[si]->Render(&ctx, q);
                  auto frames = receive(rd.get());
                  grpc::Status st = rd->Finish();
                  if (st.ok()) bytes = std::move(frames.at(0).bytes);
                  return st;
                });
    } else {
      // The request a server would get, resolved and rendered by the server's own path.
      api::ResolvedFrame rf;
      check(api::resolveFrame(q.frame(), q.options(), q.avatar(), *local,
                              api::RequestLimits{kMaxImageSide}, "frame " + std::to_string(f.index),
                              nullptr, &rf),
            "frame " + std::to_string(f.index));
      const NeuralFrame out = api::renderFrame(*local, rf, cache.get());
      std::vector<std::string> chans;
      bytes = api::encodeOutput(out.image, output, &chans);
    }
    char name[64];
    std::snprintf(name, sizeof name, "frame_%06zu%s", f.index, job.extension().c_str());
    writeFileAtomic(outDir + "/" + name, bytes.data(), bytes.size());
    if (job.pngPreview) writePngBeside(outDir + "/" + name);
    nlohmann::json line = {{"file", name},
                           {"frame", f.index},
                           {"bytes", bytes.size()},
                           {"crc32", crcOf(bytes)},
                           {"pose", it.pose},
                           {"camera", it.cam},
                           {"appearance", f.appearance},
                           {"shard", shard},
                           {"shards", shards}};
    line["source"] = it.source;
    line["side"] = sideName(it.side);
    mout << line.dump() << "\n";
    mout.flush();
    ++rendered;
    if (bar) {
      const double s = std::chrono::duration<double>(Clock::now() - t0).count();
      char fps[32];
      std::snprintf(fps, sizeof fps, "%.2f fps", double(rendered) / std::max(s, 1e-9));
      bar->update(k + 1, fps);
    }
  }
  if (bar) bar->finish();
  if (!o.quiet)
    std::fprintf(stderr, "hvr batch: rendered %zu frames -> %s (manifest %s)\n", rendered,
                 outDir.c_str(), manifest.c_str());
  return 0;
}

}  // namespace hvr::client
