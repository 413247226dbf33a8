// Counter-based random numbers for deterministic sampling: the same (seed, index) gives the same
// value on every thread, run and machine.
#pragma once
#include <cstdint>

namespace hvr {

// SplitMix64's finaliser: a well-mixed 64-bit hash of x.
inline uint64_t mix64(uint64_t x) {
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

// A uniform float in [0, 1) from the hash's top 24 bits.
inline float u01(uint64_t h) { return float(h >> 40) * (1.f / 16777216.f); }

}  // namespace hvr
