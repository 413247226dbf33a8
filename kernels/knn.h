// Exact k-nearest-neighbour queries over a small point set (the 4096 posed anchors): a uniform grid
// searched in growing shells, and a brute-force reference. Ties go to the lower index.
#pragma once
#include <cstdint>
#include <vector>

namespace hvr::kern {

constexpr int kKnn = 4;

class AnchorGrid {
 public:
  void build(const float* pts, int n, int targetPerCell = 4);
  // Exact 4 nearest (squared distances ascending).
  void query4(const float* x, int32_t* idx, float* d2) const;
  int size() const { return n_; }

 private:
  std::vector<float> pts_;
  std::vector<int32_t> cellStart_, cellItems_;
  int n_ = 0, res_[3] = {1, 1, 1};
  float lo_[3] = {0, 0, 0}, inv_[3] = {1, 1, 1}, cell_[3] = {1, 1, 1};
};

void knn4Brute(const float* pts, int n, const float* x, int32_t* idx, float* d2);

}  // namespace hvr::kern
