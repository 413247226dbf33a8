// Per-pose FrameState cache (LRU, thread-safe): a stream of renders of one pose (edits, cameras,
// sampling modes) builds the pose's mesh, part codes and anchors once.
#pragma once
#include <cstdint>
#include <list>
#include <memory>
#include <mutex>
#include <string>

#include "core/render/frame_state.h"

namespace hvr {

class FrameCache {
 public:
  explicit FrameCache(size_t capacity = 8) : capacity_(capacity) {}
  // The state for (avatar, input); built on a miss. Inputs with injected part samples bypass the
  // cache.
  std::shared_ptr<const FrameState> get(const Avatar& a, const FrameInput& in);
  size_t hits() const { return hits_; }
  size_t misses() const { return misses_; }

 private:
  static std::string key(const Avatar& a, const FrameInput& in);
  size_t capacity_;
  std::mutex mu_;
  std::list<std::pair<std::string, std::shared_ptr<const FrameState>>> lru_;
  size_t hits_ = 0, misses_ = 0;
};

}  // namespace hvr
