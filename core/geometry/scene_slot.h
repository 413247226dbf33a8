// A slot for a scene pool made once, on first use, and shared by everything that holds the slot
// (the avatar holds one for its refittable proxy scenes; core/render/frame_state.cpp fills it).
#pragma once
#include <memory>
#include <mutex>

namespace hvr {

class RefitScenePool;

struct ProxySceneSlot {
  std::once_flag once;
  std::shared_ptr<RefitScenePool> pool;
};

inline std::shared_ptr<ProxySceneSlot> newProxySceneSlot() {
  return std::make_shared<ProxySceneSlot>();
}

}  // namespace hvr
