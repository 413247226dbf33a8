// Numeric helpers shared by the test suites: errors between a computed tensor and its reference.
// (PSNR is core/image/metrics.h's hvr::psnr, the one the renderer's own reports use.)
#pragma once
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <vector>

namespace hvr::test {

// max |a - b| / (max |b| + tiny) over b's size: a relative error with the reference's scale.
template <typename A>
double relErr(const A& a, const std::vector<float>& b) {
  double m = 0, s = 0;
  for (size_t i = 0; i < b.size(); ++i) {
    m = std::max(m, std::abs(double(a[i]) - double(b[i])));
    s = std::max(s, std::abs(double(b[i])));
  }
  return m / std::max(s, 1e-30);
}

// max |a - b| over a's size.
inline double maxAbs(const std::vector<float>& a, const std::vector<float>& b) {
  double m = 0;
  for (size_t i = 0; i < a.size(); ++i) m = std::max(m, std::abs(double(a[i]) - double(b[i])));
  return m;
}

}  // namespace hvr::test
