#include "kernels/mlp.h"

#include "kernels/gemm.h"

namespace hvr::kern {

Dense Dense::fromTorch(const float* W, int out, int in, const float* bias) {
  Dense d;
  d.Wt = Eigen::Map<const RowMat>(W, out, in).transpose();
  if (bias) d.b = Eigen::Map<const RowVec>(bias, out);
  return d;
}

void dense(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y) {
  Y.resize(X.rows(), L.out());
  gemm(X.data(), X.rows(), X.cols(), X.outerStride(), L, 0, Y.data(), Y.cols(), false, L.b.size() ? L.b.data() : nullptr);
}

void denseAccum(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y) {
  gemm(X.data(), X.rows(), X.cols(), X.outerStride(), L, 0, Y.data(), Y.cols(), true, nullptr);
}

void reluInPlace(RowMat& X) { X = X.cwiseMax(0.f); }
void softplus100InPlace(RowMat& X) { softplus100InPlace(X.data(), X.size()); }
void softplus100InPlace(float* x, int64_t n) {
  // Stable form max(bx, 0) + log(1 + exp(-|bx|)) with Eigen's packet exp/log (AVX2); x itself when
  // bx > 20, as PyTorch's threshold. Differs from log1p(exp(bx))/beta by < 1e-9 absolute.
  Eigen::Map<Eigen::ArrayXf> a(x, n);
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
