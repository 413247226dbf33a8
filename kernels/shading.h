// SELF shading kernels: IDW blend of the 4 nearest anchor codes -> M_albedo (sigmoid), and
// [directed occupancy, blended anchor PE, full pose] -> M_illum (sigmoid). The pose part of
// M_illum's first layer is folded into its bias once per frame.
#pragma once
#include <array>

#include "kernels/knn.h"
#include "kernels/mlp.h"

namespace hvr::kern {

struct SelfNet {
  RowMat colorDict;             // (A x 128)
  RowMat anchorEmbed;           // (A x P), P = 21 or 27
  std::array<Dense, 5> color;   // 128 -> 256 x4 -> 3, ReLU, sigmoid (weight norm folded)
  std::array<Dense, 5> shadow;  // d_in -> 256 -> (256 - d_in) -> [h, u]/sqrt2 -> 256 -> 256 -> 1
  int occDim = 16, poseDim = 48;
};

struct SelfFrame {
  RowVec shadowBias0;  // lin0 bias + W0_pose * pose
  RowVec shadowBias2;  // lin2 bias + W2_pose * pose / sqrt(2)
};

void prepareSelfFrame(const SelfNet& net, const float* fullPose48, SelfFrame* fr);

struct SelfScratch {
  RowMat feat, pe, u, h0, h1, h2, h3, cat;
  std::vector<int32_t> idx;
  std::vector<float> w;
};

// x: N points (frame N); D: N x 16 directed occupancy. Writes albedo N x 3 and illum N.
// macs accumulates the multiply-accumulates (k-NN distance work counted separately by the caller).
void shadeBatch(const SelfNet& net, const SelfFrame& fr, const AnchorGrid& grid, const float* x,
                const float* D, int N, float* albedo, float* illum, SelfScratch& s, double* macs);

// IDW weights of the reference: d clamped to >= 1e-4, w = (1/d) / sum(1/d).
void idwWeights(const float* d2, float* w);

}  // namespace hvr::kern
