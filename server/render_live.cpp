// hvr-server's RenderLive handler: a live pose stream, rendered newest pose first.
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

// RenderLive: the handler reads the first pose itself (the watchdog bounds the wait), validates it
// and returns its real status when it is bad; then a reader thread keeps only the newest pose while
// frames render, each taking a render slot only while it renders. Later bad poses and the reasons
// for closing (idle, call too long) are reported in a frame header (error_code / error_message).
Status HandRendererService::RenderLive(
    grpc::ServerContext* ctx, grpc::ServerReaderWriter<pb::FrameChunk, pb::LiveRequest>* rw) {
  uint32_t index = 0;
  return handled(ctx, "RenderLive", "", [&](Tenant& tenant, Call& call) -> Status {
    // The frames sent, in the log line whichever way the stream ends.
    struct FramesField {
      Call& call;
      const uint32_t& n;
      ~FramesField() { call.fields.push_back({"frames", std::to_string(n)}); }
    } framesField{call, index};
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
      return Status(StatusCode::INVALID_ARGUMENT,
                    api::fmtRange("preview_scale", previewScale, 0, 8));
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
    // The stream's frame states: its poses are one-shot, so they stay out of the server's shared
    // cache (where they would evict other clients' states); one entry keeps the current pose's
    // state for its preview and full frame, and each new pose's state reuses the memory of the
    // last one (a cache filling up with live poses cost ~13 MB of fresh pages per frame, at ~10 us
    // a page fault on this kind of VM, until it was full).
    FrameCache states(1);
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
        Status e =
            renderFrame(ctx, tenant, *av, f, base.options(), index, callEnd, &h, &bytes, &states);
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
}

}  // namespace hvr::server
