// PairOF (pairwise occupancy field) kernels: the part encoder Q_part, the batched local-pair
// PointNet + decoder with the exact savings of handavatar-reference.md 8.5 (items 1-6), the masked
// soft-max fusions, and a scalar per-sample reference without any shared products.
#pragma once
#include <array>
#include <cstdint>
#include <memory>
#include <vector>

#include "kernels/mlp.h"

namespace hvr::kern {

constexpr int kBones = 16;
constexpr int kPairs = 15;
constexpr int kBoneCoords = 3 * kBones;  // a point in every bone's frame
constexpr int kSlots = 2 * kPairs;       // (pair, bone of the pair) outputs per point

struct ResBlock {
  Dense fc0, fc1, shortcut;  // shortcut has no bias
  // For hvr's fused kernel: rows [fc1; shortcut (the point half)] with fc1's bias, so fc1(u) +
  // shortcut(h) is one product over [u, h]; made on first use (kernels/pairof.cpp).
  mutable std::shared_ptr<const Dense> fc1Shortcut;
};
// ResnetPointnet with blocks block_0, block_1, block_3, block_4 (block_2 absent).
struct PointNet {
  Dense fcPos;
  std::array<ResBlock, 4> blk;
  Dense fcC;
};

struct PairOFNet {
  PointNet part, local;
  std::array<Dense, 5> dec;                        // lin0..lin4, skip into lin2
  std::array<std::array<int, 2>, kPairs> pairs{};  // (a, b) bones of each kinematic pair
  float sigma = 0.05f, softBeta = 0.05f;
  float bboxPadding = 2.f;  // BoneFrame::half is the tight part box's half size times this
  // hvr's kernel: the local fc_c folded into the two layers that read its output (nothing else
  // does): lin0 o fc_c, and lin2 / sqrt(2) with fc_c in its skip half; made on first use.
  mutable std::shared_ptr<const Dense> decFolded0, decFolded2;
};

struct BoneFrame {
  Eigen::Matrix3f R;     // accumulated global rotation G_k
  Eigen::Vector3f J;     // posed joint (frame N)
  Eigen::Vector3f c;     // box centre (bone frame)
  Eigen::Vector3f half;  // half box size (bone frame), already x bbox_padding
};

struct PairOFFrame {
  std::array<BoneFrame, kBones> bones;
  RowMat z;       // (16 x 64) part codes
  RowMat latPos;  // (16 x 128) local fc_pos applied to [z_k, 0] plus its bias
  // block_0's shortcut is linear in fc_pos's output, so it splits into a per-bone row and a 3-row
  // product over the point's bone-frame xyz: latShort = latPos S (16 x 64), xyzShort = Wxyz S (3 x
  // 64).
  RowMat latShort, xyzShort;
};

// Q_part on one part's points (N x 6: xyz, normal in the bone frame) -> 64-d code.
RowVec encodePart(const PointNet& net, const RowMat& pts);
// Fills frame->latPos, latShort and xyzShort from frame->z.
void prepareLocalLatents(const PairOFNet& net, PairOFFrame* frame);

struct PairOFStats {
  int64_t samples = 0;       // points evaluated
  int64_t inBox = 0;         // points inside at least one bone box
  int64_t boneFeatures = 0;  // (bone, point) fc_pos + block_0 evaluations
  int64_t pairEvals = 0;     // (pair, point) evaluations
  int64_t slotEvals = 0;     // decoder evaluations
  double macs = 0;
  void add(const PairOFStats& o);
};

struct PairOFScratch {
  std::vector<uint16_t> inside;  // per point of the last batch: bit k = inside bone k
  std::vector<uint16_t> in;      // the same for the chunk being evaluated
  std::vector<float> q;          // per point kBones x 3 (kBoneCoords)
  std::vector<int32_t> featRow;  // per point 16: row in F0 (-1 none)
  std::vector<int32_t> pairPoint, pairId;
  std::vector<float> bX0, bA0, bR, bT, bF0, bH, bP, bT2, bS, bU, bY, bZ, bD0, bD1, bD2;
  std::vector<int32_t> stackRows;  // hvr kernel path: F0 rows of the stacked pair points
  std::vector<uint16_t> hX0, hT0, hF0, hP, hU, hY, hYn, hE0, hE1,
      hE2;                        // hvr kernel path: bfloat16 activations (only grow)
  std::vector<float> val, sval;   // per point kSlots (hard / soft slot values)
  std::vector<int32_t> slotRow;   // decoded slots: 2 * pair row + slot
  std::vector<int32_t> slotPair;  // hvr kernel path: the pair row of each slot
  std::vector<float> f;           // decoder output per slot
};

// pairofBatch works through its points in chunks of this many (about 6 pair rows each on a hand):
// the batch's intermediates then fit in L2. The chunking is fixed, so the same batch gives the same
// bytes.
constexpr int kChunkPoints = 96;

// Evaluates N points x (frame N, 3 floats each): occ[N] (alpha), soft[N*16] (soft per-bone
// occupancy after the bone mask) and optionally part[N*16] (hard per-bone occupancy).
// boneMargin > 0 (dm; fast sampling only, an approximation): a bone counts as containing x only
// within its tight part box grown by boneMargin as well as its padded box, so its pairs and its
// slot are not evaluated (and its bone mask is 0) farther out, where a fitted field gives it almost
// nothing; 0 = the reference's padded boxes alone (exact).
void pairofBatch(const PairOFNet& net, const PairOFFrame& fr, const float* x, int N, float* occ,
                 float* soft, float* part, PairOFScratch& s, PairOFStats* stats,
                 float boneMargin = 0.f);

// One point through the plain algorithm: every valid pair's two 67-d points through the full local
// PointNet, both slots decoded, then the fusions. The test oracle for pairofBatch.
void pairofScalar(const PairOFNet& net, const PairOFFrame& fr, const float* x, float* occ,
                  float* soft, float* part, float boneMargin = 0.f);

// Masked soft-max over values v[0..n): sum v m e^{v/s} / (sum m e^{v/s} + 1e-5), m = v > 0.
inline float maskedSoftmax(const float* v, int n, float sigma) {
  float num = 0, den = 0;
  for (int i = 0; i < n; ++i)
    if (v[i] > 0) {
      const float e = std::exp(v[i] / sigma);
      num += v[i] * e;
      den += e;
    }
  return num / (den + 1e-5f);
}

}  // namespace hvr::kern
