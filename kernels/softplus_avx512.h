// softplus(beta = 100) on 16 AVX-512 lanes, shared by the batched pass in kernels/mlp.cpp and the
// GEMM epilogues of kernels/gemm_avx512.cpp. Internal to kernels/: callers must have checked the
// CPU first (isaAtLeastAvx512()); the functions carry target attributes so the rest stays on the
// baseline ISA.
#pragma once
#include <immintrin.h>

namespace hvr::kern::simd {

// The AVX-512 lanes evaluate log1p(exp(-a)), a = |100 x| < 20, from a table instead: 32 intervals
// of width 0.625, a degree-6 polynomial on each (fitted at Chebyshev nodes in double by
// tools/fit_softplus_table.py; max error 4.4e-8 on the log term in f32, i.e. 4.4e-10 on the
// result), the coefficients picked by one vpermt2ps each. For x <= -0.2 the term is below 2.1e-11
// and taken as 0. (Results differ from the AVX2 lanes in the last bits; the same request on the
// same ISA path still gives the same bytes.)
alignas(64) inline constexpr float kSoftplusTab[7][32] = {
    {6.931471825e-01f, 4.287006855e-01f, 2.519290745e-01f, 1.426750571e-01f, 7.888973504e-02f,
     4.299907759e-02f, 2.324546501e-02f, 1.250957046e-02f, 6.715348456e-03f, 3.600075142e-03f,
     1.928593148e-03f, 1.032764209e-03f, 5.529314512e-04f, 2.960009151e-04f, 1.584487763e-04f,
     8.481463738e-05f, 4.539889778e-05f, 2.430053610e-05f, 1.300721306e-05f, 6.962280622e-06f,
     3.726646128e-06f, 1.994731747e-06f, 1.067703465e-06f, 5.715006068e-07f, 3.059022617e-07f,
     1.637376954e-07f, 8.764247639e-08f, 4.691164079e-08f, 2.510999053e-08f, 1.344040967e-08f,
     7.194132845e-09f, 3.850741948e-09f},
    {-4.999999702e-01f, -3.486450911e-01f, -2.227001339e-01f, -1.329642534e-01f, -7.585819066e-02f,
     -4.208773002e-02f, -2.297736891e-02f, -1.243165042e-02f, -6.692850497e-03f, -3.593602218e-03f,
     -1.926734461e-03f, -1.032230910e-03f, -5.527785979e-04f, -2.959570847e-04f, -1.584362035e-04f,
     -8.481103578e-05f, -4.539786460e-05f, -2.430023778e-05f, -1.300712665e-05f, -6.962255611e-06f,
     -3.726638852e-06f, -1.994729473e-06f, -1.067702783e-06f, -5.715003795e-07f, -3.059022049e-07f,
     -1.637376670e-07f, -8.764246218e-08f, -4.691163369e-08f, -2.510998875e-08f, -1.344040790e-08f,
     -7.194132401e-09f, -3.850741503e-09f},
    {1.249990463e-01f, 1.135446578e-01f, 8.655240387e-02f, 5.764276162e-02f, 3.505207226e-02f,
     2.015823126e-02f, 1.122470107e-02f, 6.138537079e-03f, 3.324015532e-03f, 1.790336100e-03f,
     9.615063900e-04f, 5.155800609e-04f, 2.762350487e-04f, 1.479339553e-04f, 7.920512871e-05f,
     4.240169073e-05f, 2.269777906e-05f, 1.214975873e-05f, 6.503443728e-06f, 3.481084832e-06f,
     1.863302487e-06f, 9.973573469e-07f, 5.338479241e-07f, 2.857484844e-07f, 1.529502214e-07f,
     8.186837874e-08f, 4.382099306e-08f, 2.345568895e-08f, 1.255492599e-08f, 6.720167978e-09f,
     3.597046661e-09f, 1.925360316e-09f},
    {8.837590940e-06f,  -1.144549716e-02f, -1.600060426e-02f, -1.410826109e-02f, -9.913396090e-03f,
     -6.154336967e-03f, -3.569590859e-03f, -1.995160477e-03f, -1.093054540e-03f, -5.924126017e-04f,
     -3.192219883e-04f, -1.714799291e-04f, -9.196268365e-05f, -4.927461123e-05f, -2.638928891e-05f,
     -1.412932215e-05f, -7.564071893e-06f, -4.049096788e-06f, -2.167423190e-06f, -1.160165993e-06f,
     -6.210001402e-07f, -3.323997078e-07f, -1.779214074e-07f, -9.523465394e-08f, -5.097549050e-08f,
     -2.728523008e-08f, -1.460473520e-08f, -7.817352987e-09f, -4.184327995e-09f, -2.239709307e-09f,
     -1.198830035e-09f, -6.416875364e-10f},
    {-5.246500950e-03f, -3.484848887e-03f, -2.799542272e-04f, 1.497891266e-03f, 1.702159410e-03f,
     1.276153023e-03f,  8.092753123e-04f,  4.731860827e-04f,  2.653839183e-04f, 1.456210448e-04f,
     7.898467447e-05f,  4.257773980e-05f,  2.287664392e-05f,  1.226980567e-05f, 6.574673989e-06f,
     3.521210601e-06f,  1.885353299e-06f,  1.009324592e-06f,  5.403005616e-07f, 2.892158193e-07f,
     1.548100101e-07f,  8.286495756e-08f,  4.435474210e-08f,  2.374147456e-08f, 1.270792183e-08f,
     6.802068242e-09f,  3.640886925e-09f,  1.948826878e-09f,  1.043132025e-09f, 5.583484231e-10f,
     2.988623793e-10f,  1.599695099e-10f},
    {8.047554002e-05f,  1.119704917e-03f,  8.696892182e-04f,  2.305907256e-04f,  -1.026603932e-04f,
     -1.655896340e-04f, -1.302615274e-04f, -8.348688425e-05f, -4.894205995e-05f, -2.746626706e-05f,
     -1.507331126e-05f, -8.175890798e-06f, -4.407295819e-06f, -2.367982916e-06f, -1.270052280e-06f,
     -6.805448152e-07f, -3.644800302e-07f, -1.951524666e-07f, -1.044748785e-07f, -5.592633201e-08f,
     -2.993662918e-08f, -1.602432853e-08f, -8.577321964e-09f, -4.591143021e-09f, -2.457471338e-09f,
     -1.315392351e-09f, -7.040795724e-10f, -3.768668433e-10f, -2.017223610e-10f, -1.079742129e-10f,
     -5.779443937e-11f, -3.093513640e-11f},
    {2.758509363e-04f, -4.234536755e-05f, -1.643300784e-04f, -9.259946091e-05f, -1.977941974e-05f,
     8.344210073e-06f, 1.228730162e-05f,  9.274809599e-06f,  5.816210432e-06f,  3.370094419e-06f,
     1.879525712e-06f, 1.028028578e-06f,  5.566139407e-07f,  2.997608419e-07f,  1.609750058e-07f,
     8.631418069e-08f, 4.624379102e-08f,  2.476488170e-08f,  1.325922927e-08f,  7.098169164e-09f,
     3.799666803e-09f, 2.033898605e-09f,  1.088691248e-09f,  5.827412997e-10f,  3.119209058e-10f,
     1.669597932e-10f, 8.936729828e-11f,  4.783491311e-11f,  2.560419758e-11f,  1.370494256e-11f,
     7.335728379e-12f, 3.926532710e-12f},
};

// (GCC 12 warns about the intrinsics' own _mm512_undefined_* placeholders at -O3: a known false
// positive.)
#pragma GCC diagnostic push
#ifndef __clang__  // a GCC-only warning (clang, used for the fuzz builds, does not know it)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
// log1p(exp(-|100 x|)) from a table of degree-Deg polynomials over 32 intervals of |100 x| (tab:
// Deg + 1 coefficient rows, constant term first), evaluated by Horner's rule; then softplus(100 x)
// / 100 = max(x, 0) + that / 100, and x itself above 0.2 (softplus's threshold 20 / beta).
template <int Deg>
__attribute__((target("avx512f"))) inline __m512 softplus100x16Table(const float (*tab)[32],
                                                                     __m512 v) {
  const __m512 a = _mm512_abs_ps(_mm512_mul_ps(_mm512_set1_ps(100.f), v));
  const __m512i idx = _mm512_min_epi32(_mm512_cvttps_epi32(_mm512_mul_ps(a, _mm512_set1_ps(1.6f))),
                                       _mm512_set1_epi32(31));
  const __m512 u = _mm512_fnmadd_ps(_mm512_cvtepi32_ps(idx), _mm512_set1_ps(0.625f), a);
  auto coef = [&](int j) __attribute__((target("avx512f"))) {
    return _mm512_permutex2var_ps(_mm512_load_ps(tab[j]), idx, _mm512_load_ps(tab[j] + 16));
  };
  __m512 p = coef(Deg);
  for (int j = Deg - 1; j >= 0; --j) p = _mm512_fmadd_ps(p, u, coef(j));
  p = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(a, _mm512_set1_ps(20.f), _CMP_LT_OQ), p);
  const __m512 soft =
      _mm512_fmadd_ps(p, _mm512_set1_ps(0.01f), _mm512_max_ps(v, _mm512_setzero_ps()));
  return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(v, _mm512_set1_ps(0.2f), _CMP_GT_OQ), soft, v);
}

__attribute__((target("avx512f"))) inline __m512 softplus100x16(__m512 v) {
  return softplus100x16Table<6>(kSoftplusTab, v);
}

// The bf16 GEMM kernel's variant: the same scheme with a degree-2 polynomial per interval (fitted
// the same way: tools/fit_softplus_table.py 2; max error 1.2e-4 on the log term, 1.2e-6 on the
// result). Its inputs are products of bfloat16-rounded operands (relative error up to 2^-8 each)
// and most of its outputs are stored in bfloat16 (half an ulp: 2^-9 relative, i.e. >= 1.4e-5 for
// softplus's minimum 0.0069), so the result's 1.2e-6 is below what that path rounds away anyway; 4
// permutes and 4 FMAs fewer than the f32 table. Test: Kernels.Softplus100Bf16VariantWithinItsBound.
alignas(64) inline constexpr float kSoftplusTab2[3][32] = {
    {6.931053400e-01f, 4.285915792e-01f, 2.518097162e-01f, 1.425810158e-01f, 7.882752270e-02f,
     4.296170548e-02f, 2.322416939e-02f, 1.249778178e-02f, 6.708923262e-03f, 3.596602473e-03f,
     1.926724799e-03f, 1.031761291e-03f, 5.523938453e-04f, 2.957129327e-04f, 1.582945551e-04f,
     8.473207708e-05f, 4.535469998e-05f, 2.427687650e-05f, 1.299454834e-05f, 6.955501703e-06f,
     3.723017699e-06f, 1.992789521e-06f, 1.066663799e-06f, 5.709441666e-07f, 3.056044307e-07f,
     1.635782780e-07f, 8.755714020e-08f, 4.686596355e-08f, 2.508554253e-08f, 1.342732325e-08f,
     7.187128226e-09f, 3.846992502e-09f},
    {-4.989246130e-01f, -3.455612659e-01f, -2.192463577e-01f, -1.302111447e-01f, -7.402486354e-02f,
     -4.098235071e-02f, -2.234631218e-02f, -1.208193414e-02f, -6.502136588e-03f, -3.490494099e-03f,
     -1.871248009e-03f, -1.002445817e-03f, -5.368112470e-04f, -2.874033235e-04f, -1.538556971e-04f,
     -8.235868154e-05f, -4.408505265e-05f, -2.359749305e-05f, -1.263096055e-05f, -6.760904398e-06f,
     -3.618862365e-06f, -1.937040452e-06f, -1.036823960e-06f, -5.549721322e-07f, -2.970552657e-07f,
     -1.590022407e-07f, -8.510777150e-08f, -4.555490918e-08f, -2.438378566e-08f, -1.305170017e-08f,
     -6.986071721e-09f, -3.739375032e-09f},
    {1.215390861e-01f, 1.009323522e-01f, 7.171009481e-02f, 4.551845416e-02f, 2.686901949e-02f,
     1.518757176e-02f, 8.375421166e-03f, 4.556060303e-03f, 2.460003830e-03f, 1.322916127e-03f,
     7.098836941e-04f, 3.804841836e-04f, 2.038051025e-04f, 1.091310405e-04f, 5.842568498e-05f,
     3.127646778e-05f, 1.674207670e-05f, 8.961670574e-06f, 4.796917892e-06f, 2.567628371e-06f,
     1.374359158e-06f, 7.356433684e-07f, 3.937620647e-07f, 2.107658048e-07f, 1.128148455e-07f,
     6.038544598e-08f, 3.232200640e-08f, 1.730072441e-08f, 9.260410216e-09f, 4.956740796e-09f,
     2.653152142e-09f, 1.420130014e-09f},
};

__attribute__((target("avx512f"))) inline __m512 softplus100x16Deg2(__m512 v) {
  return softplus100x16Table<2>(kSoftplusTab2, v);
}

// The same values, with the table skipped when no lane has |x| < 0.2 (then the table functions
// return max(x, 0) bit for bit: x above 0.2, 0 below -0.2). Most vectors of the trained networks'
// layers are such (76 % of the demo frame's), so the branch pays for itself.
template <int Deg>
__attribute__((target("avx512f"))) inline __m512 softplus100x16TableSparse(const float (*tab)[32],
                                                                           __m512 v) {
  if (_mm512_cmp_ps_mask(_mm512_abs_ps(v), _mm512_set1_ps(0.2f), _CMP_LT_OQ) == 0)
    return _mm512_max_ps(v, _mm512_setzero_ps());
  return softplus100x16Table<Deg>(tab, v);
}
__attribute__((target("avx512f"))) inline __m512 softplus100x16Sparse(__m512 v) {
  return softplus100x16TableSparse<6>(kSoftplusTab, v);
}
__attribute__((target("avx512f"))) inline __m512 softplus100x16Deg2Sparse(__m512 v) {
  return softplus100x16TableSparse<2>(kSoftplusTab2, v);
}
#pragma GCC diagnostic pop

}  // namespace hvr::kern::simd
