// Wall-clock helpers shared by the renderer, the server and the CLI (stage timings, progress,
// logs).
#pragma once
#include <chrono>

namespace hvr {

// Milliseconds since t0 on the steady clock.
inline double msSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace hvr
