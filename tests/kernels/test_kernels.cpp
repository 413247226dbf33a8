// The kernels against their scalar definitions, with no PyTorch fixture and no avatar: the
// vectorised softplus(beta = 100) and its bf16 variant against double references, compositing
// against its closed form, and every dispatched GEMM path (oneDNN, hvr's AVX-512 / AVX512-BF16
// kernel, Eigen) against the Eigen oracle with the bounds derived below. ctest
// Gemm.paths_capped_at_avx2 runs them again with HVR_ISA_MAX=avx2.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <random>

#include "kernels/composite.h"
#include "kernels/gemm.h"
#include "kernels/gemm_avx512.h"
#include "kernels/mlp.h"

using namespace hvr;

// The vectorised softplus(beta = 100) against log1p(exp(100 x)) / 100 in double (PyTorch's
// threshold: x itself when 100 x > 20). Bound: the log term to 3e-9 absolute (its polynomial errors
// are < 2e-9), the result to 2 f32 ulp of max(|x|, 0.01) beyond that. Odd lengths exercise the
// tail.
TEST(Kernels, Softplus100MatchesDoubleReference) {
  std::vector<float> xs;
  for (int i = -40000; i <= 40000; ++i)
    xs.push_back(float(i) * 1e-5f);  // [-0.4, 0.4], the active range
  for (float v : {-90.f, -1.f, -0.8731f, 0.19999f, 0.2f, 0.20001f, 5.f, 1e-30f, -1e-30f, 0.f})
    xs.push_back(v);
  for (size_t len : {xs.size(), size_t(7), size_t(13)}) {
    std::vector<float> y(xs.begin(), xs.begin() + std::ptrdiff_t(len));
    kern::softplus100InPlace(y.data(), int64_t(len));
    for (size_t i = 0; i < len; ++i) {
      const double x = xs[i], bx = 100.0 * x;
      const double ref = bx > 20 ? x : std::log1p(std::exp(bx)) / 100.0;
      const double tol = 3e-11 + 2.0 * std::ldexp(1.0, -23) * std::max(std::abs(x), 0.01);
      ASSERT_NEAR(y[i], ref, tol) << "x = " << x;
    }
  }
}

// The bf16 kernel's cheaper softplus (a degree-2 table): within 1.2e-6 + 2 f32 ulp of the double
// reference - the fit's 1.19e-4 on the log term, times 0.01 - which is below half a bfloat16 ulp of
// softplus's smallest value (0.0069 * 2^-9 = 1.35e-5), so rounding to bfloat16 hides it but at
// ties.
TEST(Kernels, Softplus100Bf16VariantWithinItsBound) {
  if (!kern::isaAtLeastAvx512()) GTEST_SKIP() << "AVX-512 only (the bf16 kernel's epilogue)";
  std::vector<float> xs;
  for (int i = -40000; i <= 40000; ++i) xs.push_back(float(i) * 1e-5f);
  for (float v : {-90.f, -1.f, 0.19999f, 0.2f, 0.20001f, 5.f, 0.f}) xs.push_back(v);
  std::vector<float> y = xs;
  kern::detail::softplus100Deg2Avx512(y.data(), int64_t(y.size()));
  double worst = 0;
  for (size_t i = 0; i < xs.size(); ++i) {
    const double x = xs[i], bx = 100.0 * x;
    const double ref = bx > 20 ? x : std::log1p(std::exp(bx)) / 100.0;
    worst = std::max(worst, std::abs(y[i] - ref));
    ASSERT_NEAR(y[i], ref, 1.2e-6 + 2.0 * std::ldexp(1.0, -23) * std::max(std::abs(x), 0.01))
        << "x = " << x;
  }
  std::printf("degree-2 softplus: worst |error| %.2e (half a bf16 ulp at the minimum: 1.35e-5)\n",
              worst);
  EXPECT_LT(worst, 1.35e-5 / 5);
}

// Compositing against the closed form: constant alpha a over n samples at t_i = i gives
// w_i = a (1 - a + 1e-10)^i, A = 1 - (1 - a + 1e-10)^n (up to the 1e-10 term), expected depth
// sum i w_i / A, and the directed occupancy is the running maximum of the soft occupancies.
TEST(Kernels, CompositingMatchesClosedForm) {
  for (double a : {0.0, 0.05, 0.3, 1.0}) {
    kern::RayAccum r;
    const int n = 40;
    double sumW = 0, sumWt = 0;
    for (int i = 0; i < n; ++i) {
      float soft[16];
      for (int k = 0; k < 16; ++k) soft[k] = float(0.01 * k + (i == 7 ? 0.5 : 0.0) + 1e-3 * i);
      const float w = kern::compositeSample(r, float(a), soft, float(i));
      const double wRef = a * std::pow(1.0 - a + 1e-10, i);
      ASSERT_NEAR(w, wRef, 1e-6) << "a " << a << " sample " << i;
      sumW += wRef;
      sumWt += wRef * i;
      for (int k = 0; k < 16; ++k)
        ASSERT_FLOAT_EQ(r.D[k],
                        float(0.01 * k + (i >= 7 ? 0.5 + 7e-3 : 0.0) + (i >= 7 ? 0.0 : 1e-3 * i)))
            << k;
    }
    EXPECT_NEAR(r.A, 1.0 - std::pow(1.0 - a + 1e-10, n), 1e-5);
    EXPECT_NEAR(r.A, sumW, 1e-5);
    EXPECT_NEAR(r.T, std::pow(1.0 - a + 1e-10, n), 1e-6);
    if (a > 0) {
      EXPECT_NEAR(r.wt / r.A, sumWt / sumW, 1e-4);
    }
  }
}

TEST(Gemm, DispatchedPathsAgreeWithEigenOracle) {
  std::printf("GEMM backend: %s; native bf16: %s\n",
              kern::describe({kern::GemmBackend::Dnnl, kern::Precision::F32}).c_str(),
              kern::nativeBf16() ? "yes" : "no");
  std::mt19937 g(7);
  std::normal_distribution<float> n(0.f, 0.5f);
  for (auto [K, N] : {std::pair{64, 128}, {128, 128}, {256, 256}, {67, 64}, {85, 256}}) {
    for (int M : {1, 17, 300}) {
      kern::RowMat W(N, K), X(M, K);
      kern::RowVec b(N);
      for (int i = 0; i < W.size(); ++i) W.data()[i] = n(g) / std::sqrt(float(K));
      for (int i = 0; i < X.size(); ++i) X.data()[i] = n(g);
      for (int i = 0; i < N; ++i) b[i] = n(g);
      const kern::Dense L = kern::Dense::fromTorch(W.data(), N, K, b.data());
      // Sum |x||w| per output: the scale of every rounding bound.
      const kern::RowMat absXW = X.cwiseAbs() * L.Wt.cwiseAbs();
      for (kern::Act act : {kern::Act::None, kern::Act::Relu, kern::Act::Softplus100})
        for (bool acc : {false, true}) {
          kern::RowMat ye = kern::RowMat::Constant(M, N, 0.25f), yd = ye, yb = ye, yh = ye, yf = ye;
          {
            kern::GemmScope s({kern::GemmBackend::Eigen, kern::Precision::F32});
            kern::matmulRows(X, L, 0, ye, acc, L.b.data(), act);
          }
          {
            kern::GemmScope s({kern::GemmBackend::Dnnl, kern::Precision::F32});
            kern::matmulRows(X, L, 0, yd, acc, L.b.data(), act);
          }
          {
            kern::GemmScope s({kern::GemmBackend::Dnnl, kern::Precision::BF16});
            kern::matmulRows(X, L, 0, yb, acc, L.b.data(), act);
          }
          {
            kern::GemmScope s(
                {kern::GemmBackend::Hvr,
                 kern::Precision::BF16});  // hvr's AVX512-BF16 kernel where the CPU has it
            kern::matmulRows(X, L, 0, yh, acc, L.b.data(), act);
          }
          {
            kern::GemmScope s(
                {kern::GemmBackend::Hvr,
                 kern::Precision::F32});  // hvr's AVX-512 f32 kernel where the CPU has it
            kern::matmulRows(X, L, 0, yf, acc, L.b.data(), act);
          }
          // f32: two summation orders of K products each within K u |x||w| of the exact sum (u =
          // 2^-24), plus the bias/accumulator additions; the activations are 1-Lipschitz. bf16: x
          // and w rounded to 8 significant bits (u = 2^-8): |x~w~ - xw| <= (2u + u^2)|x||w|, plus
          // the f32 terms. Without native bf16 the bf16 request runs f32 (checked against f32).
          const double uf = std::ldexp(1.0, -24), ub = std::ldexp(1.0, -8);
          const bool bf = kern::nativeBf16();
          for (int i = 0; i < M; ++i)
            for (int j = 0; j < N; ++j) {
              const double s = absXW(i, j) + std::abs(b[j]) + 0.25;
              const double f32Bound = 2.0 * (K + 2) * uf * s + 1e-30;
              const double bfBound = (2 * ub + ub * ub) * absXW(i, j) + f32Bound;
              ASSERT_LE(std::abs(double(yd(i, j)) - ye(i, j)), f32Bound)
                  << "f32 K=" << K << " N=" << N << " M=" << M << " act " << int(act);
              ASSERT_LE(std::abs(double(yf(i, j)) - ye(i, j)), f32Bound)
                  << "hvr f32 K=" << K << " N=" << N << " M=" << M << " act " << int(act);
              ASSERT_LE(std::abs(double(yb(i, j)) - ye(i, j)), bf ? bfBound : f32Bound)
                  << "bf16 K=" << K << " N=" << N << " M=" << M << " act " << int(act);
              ASSERT_LE(std::abs(double(yh(i, j)) - ye(i, j)), bf ? bfBound : f32Bound)
                  << "hvr bf16 K=" << K << " N=" << N << " M=" << M << " act " << int(act);
            }
        }
    }
  }
}

// gemmEx's fused forms (two sources side by side, one rectified and read through a row index, an
// addend repeating every P rows, accumulation, softplus) against the same product written out in
// double on the bf16-rounded operands: the only difference left is f32 accumulation order, K u
// |x||w| (u = 2^-24), and the rounding of the epilogue's few additions. On a CPU without
// AVX512-BF16 the request runs oneDNN/Eigen in f32 and is held to the bf16 bound against the
// unrounded product.
TEST(Gemm, FusedEpilogueAndSourcesMatchTheirDefinition) {
  std::mt19937 g(11);
  std::normal_distribution<float> n(0.f, 0.5f);
  const int K1 = 64, K2 = 40, N = 72, M = 23, P = 5, Rsrc = 31;
  kern::RowMat W(N, K1 + K2), A(Rsrc, K1), B(M, K2), Add(P, N), Y0(M, N);
  kern::RowVec b(N);
  for (auto* m : {&W, &A, &B, &Add, &Y0})
    for (int i = 0; i < m->size(); ++i) m->data()[i] = n(g);
  for (int i = 0; i < N; ++i) b[i] = n(g);
  const kern::Dense L = kern::Dense::fromTorch(W.data(), N, K1 + K2, b.data());
  std::vector<int32_t> rows(M);
  for (int i = 0; i < M; ++i) rows[size_t(i)] = (i * 7 + 3) % Rsrc;
  const kern::GemmSource src[2] = {{A.data(), K1, K1, true, rows.data()},
                                   {B.data(), K2, K2, false, nullptr}};
  kern::GemmEpilogue e;
  e.bias = b.data();
  e.addend = Add.data();
  e.ldAdd = N;
  e.addPeriod = P;
  e.accumulate = true;
  e.act = kern::Act::Softplus100;
  kern::RowMat Y = Y0;
  {
    kern::GemmScope s({kern::GemmBackend::Hvr, kern::Precision::BF16});
    kern::gemmEx(src, 2, M, L, 0, Y.data(), N, e);
  }
  const bool native = kern::isaHasAvx512Bf16();
  auto rb = [&](float v) {
    return native ? double(kern::bf16ToFloat(kern::toBf16(v))) : double(v);
  };
  const double uf = std::ldexp(1.0, -24), ub = std::ldexp(1.0, -8);
  for (int i = 0; i < M; ++i)
    for (int j = 0; j < N; ++j) {
      double acc = 0, mag = 0;
      for (int k = 0; k < K1 + K2; ++k) {
        const float x = k < K1 ? std::max(A(rows[size_t(i)], k), 0.f) : B(i, k - K1);
        acc += rb(x) * rb(L.Wt(k, j));
        mag += std::abs(double(x) * L.Wt(k, j));
      }
      const double pre = acc + b[j] + Add(i % P, j) + Y0(i, j);
      const double want = 100 * pre > 20 ? pre : std::log1p(std::exp(100 * pre)) / 100;
      const double sum = mag + std::abs(b[j]) + std::abs(Add(i % P, j)) + std::abs(Y0(i, j));
      const double bound =
          (native ? 0.0 : (2 * ub + ub * ub) * mag) + 2.0 * (K1 + K2 + 4) * uf * sum + 1e-6;
      ASSERT_LE(std::abs(double(Y(i, j)) - want), bound) << "row " << i << " col " << j;
    }
}

// bfloat16 sources (PairOF's activations) are read in place by hvr's kernel - gathered through
// their row index and rectified in the register - instead of through a converted copy: the same
// product, to the bit, as the same values given in f32 (which the kernel rounds to bfloat16 first),
// for every epilogue.
TEST(Gemm, Bf16SourcesReadInPlaceEqualTheirF32Values) {
  if (!kern::isaHasAvx512Bf16()) GTEST_SKIP() << "hvr's bf16 kernel needs AVX512-BF16";
  std::mt19937 g(12);
  std::normal_distribution<float> n(0.f, 0.5f);
  const int K1 = 64, K2 = 128, N = 136, M = 29, Rsrc = 37;
  kern::RowMat W(N, K1 + K2), A(Rsrc, K1), B(M, K2), Add(M, N);
  kern::RowVec b(N);
  for (auto* m : {&W, &A, &B, &Add})
    for (int i = 0; i < m->size(); ++i) m->data()[i] = n(g);
  for (int i = 0; i < N; ++i) b[i] = n(g);
  // The f32 values the bf16 sources hold, so both runs multiply the same numbers.
  std::vector<uint16_t> Ab(size_t(A.size())), Bb(size_t(B.size()));
  for (int i = 0; i < A.size(); ++i)
    Ab[size_t(i)] = kern::toBf16(A.data()[i]), A.data()[i] = kern::bf16ToFloat(Ab[size_t(i)]);
  for (int i = 0; i < B.size(); ++i)
    Bb[size_t(i)] = kern::toBf16(B.data()[i]), B.data()[i] = kern::bf16ToFloat(Bb[size_t(i)]);
  const kern::Dense L = kern::Dense::fromTorch(W.data(), N, K1 + K2, b.data());
  std::vector<int32_t> rows(M);
  for (int i = 0; i < M; ++i) rows[size_t(i)] = (i * 5 + 2) % Rsrc;
  const kern::GemmScope scope({kern::GemmBackend::Hvr, kern::Precision::BF16});
  for (int variant = 0; variant < 4; ++variant) {
    kern::GemmEpilogue e;
    e.bias = b.data();
    e.act = variant == 1   ? kern::Act::Softplus100
            : variant == 2 ? kern::Act::Relu
                           : kern::Act::None;
    if (variant == 3) {
      e.addend = Add.data();
      e.ldAdd = N;
      e.addPeriod = M;
    }
    const bool relu = variant != 2;
    const kern::GemmSource f32[2] = {{A.data(), K1, K1, relu, rows.data(), nullptr},
                                     {B.data(), K2, K2, false, nullptr, nullptr}};
    const kern::GemmSource bf[2] = {{nullptr, K1, K1, relu, rows.data(), Ab.data()},
                                    {nullptr, K2, K2, false, nullptr, Bb.data()}};
    kern::RowMat Yf(M, N), Yb(M, N);
    std::vector<uint16_t> Of(size_t(M) * N), Ob(size_t(M) * N);
    kern::gemmEx(f32, 2, M, L, 0, Yf.data(), N, e);
    kern::gemmEx(bf, 2, M, L, 0, Yb.data(), N, e);
    EXPECT_EQ(0, std::memcmp(Yf.data(), Yb.data(), sizeof(float) * size_t(M) * N))
        << "variant " << variant;
    kern::GemmEpilogue eb = e;  // bf16 outputs too
    eb.outBf16 = Of.data();
    eb.ldOut = N;
    kern::gemmEx(f32, 2, M, L, 0, nullptr, 0, eb);
    eb.outBf16 = Ob.data();
    kern::gemmEx(bf, 2, M, L, 0, nullptr, 0, eb);
    EXPECT_EQ(Of, Ob) << "variant " << variant;
    // One source, a sub-block of W's rows (r0 > 0).
    const kern::GemmSource f1{B.data(), K2, K2, true, nullptr, nullptr},
        b1{nullptr, K2, K2, true, nullptr, Bb.data()};
    kern::gemmEx(&f1, 1, M, L, K1, Yf.data(), N, e);
    kern::gemmEx(&b1, 1, M, L, K1, Yb.data(), N, e);
    EXPECT_EQ(0, std::memcmp(Yf.data(), Yb.data(), sizeof(float) * size_t(M) * N))
        << "variant " << variant << ", r0 " << K1;
  }
}
