// Batched dense layers over row-major activations (one sample per row): Y = X Wt + b, with the
// activations of the HandAvatar networks. No I/O, no logging, no exceptions.
#pragma once
#include <Eigen/Core>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

namespace hvr::kern {

namespace detail {
struct PackedBf16;
struct PackedF32;
}  // namespace detail

using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using RowVec = Eigen::Matrix<float, 1, Eigen::Dynamic>;

// A linear layer stored transposed for row-batched products: Wt is (in x out).
struct Dense {
  RowMat Wt;
  RowVec b;  // empty = no bias
  // bf16 copy of Wt, made on first bf16 use (kernels/gemm.cpp)
  mutable std::vector<uint16_t> WtBf16;
  // hvr's kernel layouts, made on first use
  mutable std::shared_ptr<const detail::PackedBf16> packedBf16;
  mutable std::shared_ptr<const detail::PackedF32> packedF32;
  int in() const { return int(Wt.rows()); }
  int out() const { return int(Wt.cols()); }
  // From a PyTorch (out x in) row-major weight.
  static Dense fromTorch(const float* W, int out, int in, const float* bias);
};

// Y = X Wt (+ b). Y is resized.
void dense(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y);
// Y += X Wt (no bias).
void denseAccum(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y);

inline float softplus100(float x) {
  // PyTorch Softplus(beta=100, threshold=20): x when beta*x > 20, else log1p(exp(beta*x))/beta.
  const float bx = 100.f * x;
  return bx > 20.f ? x : std::log1p(std::exp(bx)) * 0.01f;
}
inline float sigmoid(float x) { return 1.f / (1.f + std::exp(-x)); }

void reluInPlace(RowMat& X);
void softplus100InPlace(RowMat& X);
void softplus100InPlace(float* x, int64_t n);
void sigmoidInPlace(RowMat& X);

}  // namespace hvr::kern
