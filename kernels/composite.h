// Front-to-back compositing of one ray (handavatar-reference.md 1.6 and 3.6): the occupancy is the
// per-sample alpha, T_i = prod_{j<i} (1 - alpha_j + 1e-10), w_i = alpha_i T_i, A = sum w_i, and the
// directed soft occupancy is the running maximum of the soft per-bone occupancy along the ray.
#pragma once

#include <algorithm>

namespace hvr::kern {

struct RayAccum {
  float T = 1.f;     // transmittance before the next sample
  float A = 0.f;     // accumulated alpha
  float wt = 0.f;    // sum of w t (expected depth = wt / A)
  float D[16] = {};  // directed soft occupancy up to and including the last sample
};

// Adds one sample (samples in ascending t) and returns its weight. soft: the sample's 16 soft
// per-bone occupancies.
inline float compositeSample(RayAccum& r, float alpha, const float* soft, float t) {
  for (int k = 0; k < 16; ++k) r.D[k] = std::max(r.D[k], soft[k]);
  const float w = alpha * r.T;
  r.T *= (1.f - alpha) + 1e-10f;
  r.A += w;
  r.wt += w * t;
  return w;
}

}  // namespace hvr::kern
