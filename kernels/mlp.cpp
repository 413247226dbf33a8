#include "kernels/mlp.h"

#include "kernels/gemm.h"

#include <algorithm>
#if defined(__AVX2__)
#include <immintrin.h>
#endif
#if defined(__AVX2__) && defined(__FMA__)
#include "kernels/softplus_avx512.h"
#endif

namespace hvr::kern {

Dense Dense::fromTorch(const float* W, int out, int in, const float* bias) {
  Dense d;
  d.Wt = Eigen::Map<const RowMat>(W, out, in).transpose();
  if (bias) d.b = Eigen::Map<const RowVec>(bias, out);
  return d;
}

void dense(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y) {
  Y.resize(X.rows(), L.out());
  gemm(X.data(), X.rows(), X.cols(), X.outerStride(), L, 0, Y.data(), Y.cols(), false,
       L.b.size() ? L.b.data() : nullptr);
}

void denseAccum(const Dense& L, const Eigen::Ref<const RowMat>& X, RowMat& Y) {
  gemm(X.data(), X.rows(), X.cols(), X.outerStride(), L, 0, Y.data(), Y.cols(), true, nullptr);
}

void reluInPlace(RowMat& X) { X = X.cwiseMax(0.f); }
void softplus100InPlace(RowMat& X) { softplus100InPlace(X.data(), X.size()); }
namespace {
// softplus(beta = 100) as max(x, 0) + log1p(exp(-|100 x|)) / 100, and x itself once 100 x > 20
// (PyTorch's threshold), in one pass. exp: Cephes' range reduction (two-part ln 2) and degree-6
// polynomial, 2^n through the exponent bits (argument clamped at -87.3, where the term is below
// 1e-40 anyway). log1p(e) for e in [0, 1]: 2 atanh(s) with s = e / (2 + e) in [0, 1/3], the odd
// series to s^17 (truncation < 2e-9 relative), so small e keep full relative accuracy (log(1 + e)
// would round 1 + e). Against log1p(exp(bx)) / beta in double: < 2e-9 absolute on the log term,
// i.e. a few f32 ulp of x.
constexpr float kExpC[] = {1.9875691500e-4f, 1.3981999507e-3f, 8.3334519073e-3f,
                           4.1665795894e-2f, 1.6666665459e-1f, 5.0000001201e-1f};
constexpr float kAtanhC[] = {1.f / 17, 1.f / 15, 1.f / 13, 1.f / 11,
                             1.f / 9,  1.f / 7,  1.f / 5,  1.f / 3};

#if defined(__AVX2__) && defined(__FMA__)
inline __m256 softplus100x8(__m256 x) {
  const __m256 bx = _mm256_mul_ps(_mm256_set1_ps(100.f), x);
  const __m256 absMask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  __m256 y = _mm256_max_ps(_mm256_xor_ps(_mm256_and_ps(bx, absMask), _mm256_set1_ps(-0.f)),
                           _mm256_set1_ps(-87.3f));
  const __m256 n = _mm256_floor_ps(
      _mm256_fmadd_ps(y, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), y);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 p = _mm256_set1_ps(kExpC[0]);
  for (int i = 1; i < 6; ++i) p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(kExpC[i]));
  p = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.f)));
  const __m256i e2n =
      _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  const __m256 e = _mm256_mul_ps(p, _mm256_castsi256_ps(e2n));
  const __m256 s = _mm256_div_ps(e, _mm256_add_ps(e, _mm256_set1_ps(2.f)));
  const __m256 s2 = _mm256_mul_ps(s, s);
  __m256 q = _mm256_set1_ps(kAtanhC[0]);
  for (int i = 1; i < 8; ++i) q = _mm256_fmadd_ps(q, s2, _mm256_set1_ps(kAtanhC[i]));
  q = _mm256_fmadd_ps(q, s2, _mm256_set1_ps(1.f));
  const __m256 l = _mm256_mul_ps(_mm256_add_ps(s, s), q);  // log1p(e)
  const __m256 soft =
      _mm256_fmadd_ps(l, _mm256_set1_ps(0.01f), _mm256_max_ps(x, _mm256_setzero_ps()));
  return _mm256_blendv_ps(soft, x, _mm256_cmp_ps(x, _mm256_set1_ps(0.2f), _CMP_GT_OQ));
}
#define HVR_SOFTPLUS_AVX512 1
using simd::softplus100x16;
#pragma GCC diagnostic push
#ifndef __clang__  // a GCC-only warning (clang, used for the fuzz builds, does not know it)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
__attribute__((target("avx512f"))) void softplus100Avx512(float* x, int64_t n) {
  int64_t i = 0;
  for (; i + 32 <= n; i += 32) {  // two independent vectors per step: the polynomial chains overlap
    const __m512 a = softplus100x16(_mm512_loadu_ps(x + i)),
                 b = softplus100x16(_mm512_loadu_ps(x + i + 16));
    _mm512_storeu_ps(x + i, a);
    _mm512_storeu_ps(x + i + 16, b);
  }
  for (; i + 16 <= n; i += 16) _mm512_storeu_ps(x + i, softplus100x16(_mm512_loadu_ps(x + i)));
  if (i < n) {
    const __mmask16 m = __mmask16((1u << (n - i)) - 1);
    _mm512_mask_storeu_ps(x + i, m, softplus100x16(_mm512_maskz_loadu_ps(m, x + i)));
  }
}
#pragma GCC diagnostic pop
#else
inline float softplus100x1(float x) {
  const float y = std::max(-std::abs(100.f * x), -87.3f);
  const float n = std::floor(y * 1.44269504088896341f + 0.5f);
  float r = y - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float p = kExpC[0];
  for (int i = 1; i < 6; ++i) p = p * r + kExpC[i];
  p = p * (r * r) + (r + 1.f);
  const float e = std::ldexp(p, int(n));
  const float s = e / (e + 2.f), s2 = s * s;
  float q = kAtanhC[0];
  for (int i = 1; i < 8; ++i) q = q * s2 + kAtanhC[i];
  q = q * s2 + 1.f;
  return x > 0.2f ? x : (s + s) * q * 0.01f + std::max(x, 0.f);
}
#endif
}  // namespace

void softplus100InPlace(float* x, int64_t n) {
#if defined(HVR_SOFTPLUS_AVX512)
  static const bool wide = isaAtLeastAvx512();
  if (wide) return softplus100Avx512(x, n);
#endif
#if defined(__AVX2__) && defined(__FMA__)
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) _mm256_storeu_ps(x + i, softplus100x8(_mm256_loadu_ps(x + i)));
  if (i < n) {  // the tail through the same lanes, so every element gets identical arithmetic
    alignas(32) float t[8] = {};
    std::copy(x + i, x + n, t);
    _mm256_store_ps(t, softplus100x8(_mm256_load_ps(t)));
    std::copy(t, t + (n - i), x + i);
  }
#else
  for (int64_t i = 0; i < n; ++i) x[i] = softplus100x1(x[i]);
#endif
}
void sigmoidInPlace(RowMat& X) {
  Eigen::Map<Eigen::ArrayXf> a(X.data(), X.size());
  a = 1.f / (1.f + (-a).exp());
}

}  // namespace hvr::kern
