#include "server/metrics.h"

#include <cstdio>

#include "proto/status.h"

namespace hvr::server {

void Metrics::call(const std::string& rpc, int code) {
  std::lock_guard<std::mutex> l(mu_);
  ++calls_[{rpc, code}];
}

void Metrics::frame(double s, int64_t samples) {
  std::lock_guard<std::mutex> l(mu_);
  for (size_t i = 0; i < kRenderBuckets.size(); ++i)
    if (s <= kRenderBuckets[i]) ++buckets_[i];
  ++frames_;
  renderSum_ += s;
  samples_ += samples;
}

void Metrics::rejected(const std::string& reason) {
  std::lock_guard<std::mutex> l(mu_);
  ++rejected_[reason];
}

std::string Metrics::prometheus(const Gauges& g) const {
  std::lock_guard<std::mutex> l(mu_);
  std::string o;
  char b[1024];
  o += "# HELP hvr_calls_total Finished gRPC calls by method and status code.\n# TYPE "
       "hvr_calls_total counter\n";
  for (auto& [k, n] : calls_) {
    std::snprintf(b, sizeof b, "hvr_calls_total{rpc=\"%s\",code=\"%s\"} %llu\n", k.first.c_str(),
                  api::statusCodeName(k.second), (unsigned long long)n);
    o += b;
  }
  o += "# HELP hvr_render_seconds Wall time of one frame's render (frame state excluded).\n# TYPE "
       "hvr_render_seconds histogram\n";
  for (size_t i = 0; i < kRenderBuckets.size(); ++i) {
    std::snprintf(b, sizeof b, "hvr_render_seconds_bucket{le=\"%g\"} %llu\n", kRenderBuckets[i],
                  (unsigned long long)buckets_[i]);
    o += b;
  }
  std::snprintf(b, sizeof b,
                "hvr_render_seconds_bucket{le=\"+Inf\"} %llu\nhvr_render_seconds_sum "
                "%.6f\nhvr_render_seconds_count %llu\n",
                (unsigned long long)frames_, renderSum_, (unsigned long long)frames_);
  o += b;
  std::snprintf(b, sizeof b,
                "# HELP hvr_samples_total Ray samples evaluated by PairOF.\n# TYPE "
                "hvr_samples_total counter\nhvr_samples_total %lld\n",
                (long long)samples_);
  o += b;
  o += "# HELP hvr_rejected_total Requests refused by admission control, by reason.\n# TYPE "
       "hvr_rejected_total counter\n";
  for (auto& [r, n] : rejected_) {
    std::snprintf(b, sizeof b, "hvr_rejected_total{reason=\"%s\"} %llu\n", r.c_str(),
                  (unsigned long long)n);
    o += b;
  }
  std::snprintf(b, sizeof b,
                "# HELP hvr_frames_in_flight Frames being rendered.\n# TYPE hvr_frames_in_flight "
                "gauge\nhvr_frames_in_flight %d\n"
                "# HELP hvr_frames_queued Frames waiting for a render slot.\n# TYPE "
                "hvr_frames_queued gauge\nhvr_frames_queued %d\n",
                g.inFlight, g.queued);
  o += b;
  std::snprintf(
      b, sizeof b,
      "# HELP hvr_streams_open Open RenderSequence and RenderLive calls.\n# TYPE hvr_streams_open "
      "gauge\nhvr_streams_open %d\n"
      "# HELP hvr_avatars Avatars served.\n# TYPE hvr_avatars gauge\nhvr_avatars %d\n"
      "# HELP hvr_ready 1 while serving, 0 while draining.\n# TYPE hvr_ready gauge\nhvr_ready %d\n",
      g.streams, g.avatars, g.ready ? 1 : 0);
  o += b;
  return o;
}

}  // namespace hvr::server
