#include "kernels/knn.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace hvr::kern {

namespace {
inline void insert4(int32_t* idx, float* d2, int32_t i, float d) {
  if (d > d2[3] || (d == d2[3] && i > idx[3])) return;
  int p = 3;
  while (p > 0 && (d < d2[p - 1] || (d == d2[p - 1] && i < idx[p - 1]))) {
    d2[p] = d2[p - 1];
    idx[p] = idx[p - 1];
    --p;
  }
  d2[p] = d;
  idx[p] = i;
}
}  // namespace

void knn4Brute(const float* pts, int n, const float* x, int32_t* idx, float* d2) {
  for (int k = 0; k < 4; ++k) {
    idx[k] = std::numeric_limits<int32_t>::max();
    d2[k] = std::numeric_limits<float>::infinity();
  }
  for (int i = 0; i < n; ++i) {
    const float dx = pts[3 * i] - x[0], dy = pts[3 * i + 1] - x[1], dz = pts[3 * i + 2] - x[2];
    insert4(idx, d2, i, dx * dx + dy * dy + dz * dz);
  }
}

void AnchorGrid::build(const float* pts, int n, int targetPerCell) {
  n_ = n;
  pts_.assign(pts, pts + 3 * n);
  float hi[3];
  for (int a = 0; a < 3; ++a) {
    lo_[a] = std::numeric_limits<float>::infinity();
    hi[a] = -lo_[a];
  }
  for (int i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) {
      lo_[a] = std::min(lo_[a], pts[3 * i + a]);
      hi[a] = std::max(hi[a], pts[3 * i + a]);
    }
  float ext[3], vol = 1;
  for (int a = 0; a < 3; ++a) {
    ext[a] = std::max(hi[a] - lo_[a], 1e-6f);
    vol *= ext[a];
  }
  const float cellSide = std::cbrt(vol * float(targetPerCell) / float(std::max(n, 1)));
  for (int a = 0; a < 3; ++a) {
    res_[a] = std::clamp(int(std::ceil(ext[a] / cellSide)), 1, 64);
    cell_[a] = ext[a] / float(res_[a]);
    inv_[a] = 1.f / cell_[a];
  }
  const int cells = res_[0] * res_[1] * res_[2];
  cellStart_.assign(size_t(cells) + 1, 0);
  std::vector<int32_t> cellOf(static_cast<size_t>(n));
  for (int i = 0; i < n; ++i) {
    int c[3];
    for (int a = 0; a < 3; ++a)
      c[a] = std::clamp(int((pts[3 * i + a] - lo_[a]) * inv_[a]), 0, res_[a] - 1);
    cellOf[size_t(i)] = (c[2] * res_[1] + c[1]) * res_[0] + c[0];
    cellStart_[size_t(cellOf[size_t(i)]) + 1]++;
  }
  for (int c = 0; c < cells; ++c) cellStart_[size_t(c) + 1] += cellStart_[size_t(c)];
  cellItems_.resize(size_t(n));
  std::vector<int32_t> fill(cellStart_.begin(), cellStart_.end() - 1);
  for (int i = 0; i < n; ++i) cellItems_[size_t(fill[size_t(cellOf[size_t(i)])]++)] = i;
}

void AnchorGrid::query4(const float* x, int32_t* idx, float* d2) const {
  for (int k = 0; k < 4; ++k) {
    idx[k] = std::numeric_limits<int32_t>::max();
    d2[k] = std::numeric_limits<float>::infinity();
  }
  int c[3];
  for (int a = 0; a < 3; ++a)
    c[a] = std::clamp(int(std::floor((x[a] - lo_[a]) * inv_[a])), 0, res_[a] - 1);
  const int maxR = std::max({res_[0], res_[1], res_[2]});
  for (int r = 0; r <= maxR; ++r) {
    // Visit the shell of cells at Chebyshev distance r from c.
    for (int z = c[2] - r; z <= c[2] + r; ++z) {
      if (z < 0 || z >= res_[2]) continue;
      for (int y = c[1] - r; y <= c[1] + r; ++y) {
        if (y < 0 || y >= res_[1]) continue;
        const bool edgeZY = z == c[2] - r || z == c[2] + r || y == c[1] - r || y == c[1] + r;
        for (int xx = c[0] - r; xx <= c[0] + r; xx += (edgeZY ? 1 : std::max(1, 2 * r))) {
          if (xx < 0 || xx >= res_[0]) continue;
          const int cell = (z * res_[1] + y) * res_[0] + xx;
          for (int32_t p = cellStart_[size_t(cell)]; p < cellStart_[size_t(cell) + 1]; ++p) {
            const int32_t i = cellItems_[size_t(p)];
            const float dx = pts_[3 * size_t(i)] - x[0], dy = pts_[3 * size_t(i) + 1] - x[1],
                        dz = pts_[3 * size_t(i) + 2] - x[2];
            insert4(idx, d2, i, dx * dx + dy * dy + dz * dz);
          }
        }
      }
    }
    // Every point not yet visited is at least (distance from x to the shell boundary) away.
    float bound = std::numeric_limits<float>::infinity();
    for (int a = 0; a < 3; ++a) {
      const float lo = lo_[a] + float(c[a] - r) * cell_[a],
                  hi = lo_[a] + float(c[a] + r + 1) * cell_[a];
      if (c[a] - r > 0) bound = std::min(bound, x[a] - lo);
      if (c[a] + r + 1 < res_[a]) bound = std::min(bound, hi - x[a]);
    }
    if (bound == std::numeric_limits<float>::infinity()) break;  // the whole grid was visited
    if (bound > 0 && d2[3] <= bound * bound) break;
  }
}

}  // namespace hvr::kern
