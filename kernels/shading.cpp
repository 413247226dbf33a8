#include "kernels/shading.h"

#include <cmath>

#include "kernels/gemm.h"

namespace hvr::kern {

namespace {
constexpr float kInvSqrt2 = 0.70710678118654752f;
}

void idwWeights(const float* d2, float* w) {
  float s = 0;
  for (int k = 0; k < kKnn; ++k) {
    const float d = std::max(std::sqrt(d2[k]), 1e-4f);
    w[k] = 1.f / d;
    s += w[k];
  }
  for (int k = 0; k < kKnn; ++k) w[k] /= s;
}

void prepareSelfFrame(const SelfNet& net, const float* pose, SelfFrame* fr) {
  const Dense& l0 = net.shadow[0];
  const int off = net.occDim + int(net.anchorEmbed.cols());
  fr->shadowBias0 = l0.b;
  for (int j = 0; j < net.poseDim; ++j) fr->shadowBias0 += pose[j] * l0.Wt.row(off + j);
  const Dense& l2 = net.shadow[2];
  const int off2 = l2.in() - net.poseDim;
  fr->shadowBias2 = l2.b;
  for (int j = 0; j < net.poseDim; ++j)
    fr->shadowBias2 += (pose[j] * kInvSqrt2) * l2.Wt.row(off2 + j);
}

void shadeBatch(const SelfNet& net, const SelfFrame& fr, const AnchorGrid& grid, const float* x,
                const float* D, int N, float* albedo, float* illum, SelfScratch& s, double* macs) {
  const Eigen::Index F = net.colorDict.cols(), P = net.anchorEmbed.cols();
  s.idx.resize(size_t(N) * kKnn);
  s.w.resize(size_t(N) * kKnn);
  s.feat.resize(N, F);
  s.pe.resize(N, P);
  for (int i = 0; i < N; ++i) {
    float d2[kKnn];
    grid.query4(x + 3 * i, &s.idx[size_t(i) * kKnn], d2);
    idwWeights(d2, &s.w[size_t(i) * kKnn]);
    const int32_t* id = &s.idx[size_t(i) * kKnn];
    const float* w = &s.w[size_t(i) * kKnn];
    s.feat.row(i) = w[0] * net.colorDict.row(id[0]) + w[1] * net.colorDict.row(id[1]) +
                    w[2] * net.colorDict.row(id[2]) + w[3] * net.colorDict.row(id[3]);
    s.pe.row(i) = w[0] * net.anchorEmbed.row(id[0]) + w[1] * net.anchorEmbed.row(id[1]) +
                  w[2] * net.anchorEmbed.row(id[2]) + w[3] * net.anchorEmbed.row(id[3]);
  }
  // M_albedo
  matmul(s.feat, net.color[0], s.h0, Act::Relu);
  for (int l = 1; l < 4; ++l) {
    matmul(s.h0, net.color[size_t(l)], s.h1, Act::Relu);
    s.h0.swap(s.h1);
  }
  dense(net.color[4], s.h0, s.h1);
  sigmoidInPlace(s.h1);
  for (int i = 0; i < N; ++i)
    for (int c = 0; c < 3; ++c) albedo[3 * i + c] = s.h1(i, c);
  // M_illum: u = [D, pe]; the pose columns are folded into shadowBias0.
  const Eigen::Index Din = net.occDim + P;
  s.u.resize(N, Din);
  s.u.leftCols(net.occDim) = Eigen::Map<const RowMat>(D, N, net.occDim);
  s.u.rightCols(P) = s.pe;
  matmulRows(s.u, net.shadow[0], 0, s.h0, false, fr.shadowBias0.data(), Act::Softplus100);
  matmul(s.h0, net.shadow[1], s.h1, Act::Softplus100);
  // Skip: [h1, u_full]/sqrt(2) with u_full = [D, pe, pose].
  const Eigen::Index h1 = s.h1.cols();
  s.cat.resize(N, h1 + Din);
  s.cat.leftCols(h1) = s.h1 * kInvSqrt2;
  s.cat.middleCols(h1, Din) = s.u * kInvSqrt2;
  // The pose block of the skip input is identical for every row: folded into shadowBias2.
  matmulRows(s.cat, net.shadow[2], 0, s.h2, false, fr.shadowBias2.data(), Act::Softplus100);
  matmul(s.h2, net.shadow[3], s.h3, Act::Softplus100);
  for (int i = 0; i < N; ++i)
    illum[i] = sigmoid(s.h3.row(i).dot(net.shadow[4].Wt.col(0)) + net.shadow[4].b[0]);
  if (macs) {
    double m = double(N) * (2.0 * kKnn * double(F + P));
    for (int l = 0; l < 5; ++l)
      m += double(N) * net.color[size_t(l)].in() * net.color[size_t(l)].out();
    m += double(N) * (double(Din) * net.shadow[0].out());
    for (int l = 1; l < 5; ++l)
      m += double(N) * net.shadow[size_t(l)].in() * net.shadow[size_t(l)].out();
    *macs += m;
  }
}

}  // namespace hvr::kern
