#include "core/render/frame_cache.h"

#include <cstring>

namespace hvr {

std::string FrameCache::key(const Avatar& a, const FrameInput& in) {
  std::string k(sizeof(const Avatar*) + 45 * 4 + 3 * 4 + 8 + 2, '\0');
  char* p = k.data();
  const Avatar* ap = &a;
  std::memcpy(p, &ap, sizeof ap);
  p += sizeof ap;
  std::memcpy(p, in.pose45.data(), 45 * 4);
  p += 45 * 4;
  std::memcpy(p, in.root.data(), 12);
  p += 12;
  std::memcpy(p, &in.seed, 8);
  p += 8;
  *p++ = in.poseHasOffset ? 1 : 0;
  *p = char(in.precision);
  return k;
}

std::shared_ptr<const FrameState> FrameCache::get(const Avatar& a, const FrameInput& in) {
  if (in.partSamples) return std::make_shared<const FrameState>(buildFrame(a, in));
  const std::string k = key(a, in);
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto it = lru_.begin(); it != lru_.end(); ++it)
      if (it->first == k) {
        lru_.splice(lru_.begin(), lru_, it);
        ++hits_;
        return lru_.front().second;
      }
    ++misses_;
  }
  auto fs = std::make_shared<const FrameState>(buildFrame(a, in));  // built outside the lock
  std::lock_guard<std::mutex> lock(mu_);
  lru_.emplace_front(k, fs);
  while (lru_.size() > capacity_) lru_.pop_back();
  return fs;
}

}  // namespace hvr
