#include "kernels/mlp.h"

namespace hvr::kern {

Dense Dense::fromTorch(const float* W, int out, int in, const float* bias) {
  Dense d;
  d.Wt = Eigen::Map<const RowMat>(W, out, in).transpose();
  if (bias) d.b = Eigen::Map<const RowVec>(bias, out);
  return d;
}

void dense(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y) {
  Y.resize(X.rows(), L.out());
  Y.noalias() = X * L.Wt;
  if (L.b.size()) Y.rowwise() += L.b;
}

void denseAccum(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y) { Y.noalias() += X * L.Wt; }

void reluInPlace(RowMat& X) { X = X.cwiseMax(0.f); }
void softplus100InPlace(RowMat& X) {
  // Stable form max(bx, 0) + log(1 + exp(-|bx|)) with Eigen's packet exp/log (AVX2); x itself when
  // bx > 20, as PyTorch's threshold. Differs from log1p(exp(bx))/beta by < 1e-9 absolute.
  Eigen::Map<Eigen::ArrayXf> a(X.data(), X.size());
  thread_local Eigen::ArrayXf t;
  t = (-100.f * a.abs()).exp();
  t = (t + 1.f).log();
  a = (a > 0.2f).select(a, a.max(0.f) + 0.01f * t);
}
void sigmoidInPlace(RowMat& X) {
  Eigen::Map<Eigen::ArrayXf> a(X.data(), X.size());
  a = 1.f / (1.f + (-a).exp());
}

}  // namespace hvr::kern
