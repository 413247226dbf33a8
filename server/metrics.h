// Server metrics in the Prometheus text exposition format (served on the HTTP side port, /metrics):
// calls by RPC and status code, render seconds (histogram), samples evaluated, admission
// rejections; the gauges (frames in flight, queued, open streams, avatars) are read when scraped.
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <mutex>
#include <string>
#include <utility>

namespace hvr::server {

class Metrics {
 public:
  // Upper bounds (seconds) of the render histogram's buckets (+Inf implied).
  static constexpr std::array<double, 10> kRenderBuckets = {0.05, 0.1, 0.25, 0.5, 1,
                                                            2.5,  5,   10,   30,  120};

  void call(const std::string& rpc, int code);        // one finished call (grpc::StatusCode)
  void frame(double renderSeconds, int64_t samples);  // one rendered frame
  void rejected(
      const std::string& reason);  // an admission refusal (queue full, tenant quota, streams)

  struct Gauges {
    int inFlight = 0, queued = 0, streams = 0, avatars = 0;
    bool ready = true;
  };
  std::string prometheus(const Gauges& g) const;

 private:
  mutable std::mutex mu_;
  std::map<std::pair<std::string, int>, uint64_t> calls_;
  std::map<std::string, uint64_t> rejected_;
  std::array<uint64_t, kRenderBuckets.size()> buckets_{};
  uint64_t frames_ = 0;
  double renderSum_ = 0;
  int64_t samples_ = 0;
};

}  // namespace hvr::server
