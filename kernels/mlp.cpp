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
  float* p = X.data();
  for (Eigen::Index i = 0, n = X.size(); i < n; ++i) p[i] = softplus100(p[i]);
}
void sigmoidInPlace(RowMat& X) {
  float* p = X.data();
  for (Eigen::Index i = 0, n = X.size(); i < n; ++i) p[i] = sigmoid(p[i]);
}

}  // namespace hvr::kern
