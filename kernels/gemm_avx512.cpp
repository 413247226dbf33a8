// The AVX-512 (f32) and AVX512-BF16 GEMM micro-kernels with fused epilogues (bias, softplus(100),
// ReLU, bf16 output) and their weight packing. Why one file of ~520 lines: the kernels are
// template-instantiated per tile shape and epilogue from tables that must live in the one
// translation unit compiled with the AVX-512 target attributes.
#include "kernels/gemm_avx512.h"

#include <immintrin.h>
#include <algorithm>
#include <array>
#include <cstring>
#include <utility>

#include "kernels/softplus_avx512.h"

namespace hvr::kern::detail {

PackedF32 packF32(const Dense& L) {
  PackedF32 p;
  p.rows = L.in();
  p.N = L.out();
  p.Npad = (p.N + 15) / 16 * 16;
  p.w.assign(size_t(p.rows * p.Npad), 0.f);
  for (int64_t r = 0; r < p.rows; ++r)
    for (int64_t n = 0; n < p.N; ++n) p.w[size_t(r * p.Npad + n)] = L.Wt(r, n);
  return p;
}

PackedBf16 packBf16(const Dense& L) {
  PackedBf16 p;
  p.rows = L.in();
  p.N = L.out();
  p.Npad = (p.N + 15) / 16 * 16;
  const int64_t KP = (p.rows + 1) / 2;
  p.w.assign(size_t(KP * p.Npad * 2), 0);
  for (int64_t r = 0; r < p.rows; ++r)
    for (int64_t n = 0; n < p.N; ++n)
      p.w[size_t(((r / 2) * p.Npad + n) * 2 + (r & 1))] = toBf16(L.Wt(r, n));
  return p;
}

namespace {

#define HVR_AVX512BF16 __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,avx512bf16")))

// rows per tile: 6 x 4 accumulators + 4 weight vectors + 1 broadcast = 29 zmm
constexpr int kMR = 6;

#pragma GCC diagnostic push
#ifndef __clang__  // a GCC-only warning (clang, used for the fuzz builds, does not know it)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#pragma GCC diagnostic ignored "-Wuninitialized"

// Up to 32 f32 values from x (rem of them; the rest 0), rectified when asked, as bf16 (round to
// nearest even): the conversion of every f32 source of the bf16 kernel.
HVR_AVX512BF16 inline __m512i bf16x32(const float* x, int64_t rem, bool relu) {
  const __mmask16 k0 = rem >= 16 ? __mmask16(0xffff) : __mmask16((1u << rem) - 1);
  const __mmask16 k1 = rem >= 32  ? __mmask16(0xffff)
                       : rem > 16 ? __mmask16((1u << (rem - 16)) - 1)
                                  : __mmask16(0);
  __m512 lo = _mm512_maskz_loadu_ps(k0, x), hi = _mm512_maskz_loadu_ps(k1, x + 16);
  if (relu) {
    lo = _mm512_max_ps(lo, _mm512_setzero_ps());
    hi = _mm512_max_ps(hi, _mm512_setzero_ps());
  }
  return (__m512i)_mm512_cvtne2ps_pbh(hi, lo);
}

// Tile rows of the sources -> bf16 pairs (round to nearest even; zero-padded to a multiple of 32
// columns).
HVR_AVX512BF16 void convertRows(const GemmSource* src, int nsrc, int64_t m0, int rows, uint32_t* A,
                                int64_t lda) {
  for (int r = 0; r < rows; ++r) {
    uint16_t* a = reinterpret_cast<uint16_t*>(A + r * lda);
    for (int s = 0; s < nsrc; ++s) {
      const GemmSource& g = src[s];
      const int64_t row = g.rows ? int64_t(g.rows[m0 + r]) : m0 + r;
      const int64_t K = g.K;
      if (g.Xb) {  // already bfloat16: copied (ReLU as a signed 16-bit max, exact for bfloat16 bit
                   // patterns)
        const uint16_t* xb = g.Xb + row * g.ldx;
        for (int64_t k = 0; k < K; k += 32) {
          const int64_t rem = K - k;
          const __mmask32 km = rem >= 32 ? __mmask32(0xffffffffu) : __mmask32((1u << rem) - 1);
          __m512i v = _mm512_maskz_loadu_epi16(km, xb + k);
          if (g.relu) v = _mm512_max_epi16(v, _mm512_setzero_si512());
          _mm512_storeu_si512(a + k, v);
        }
        a += K;
        continue;
      }
      const float* x = g.X + row * g.ldx;
      for (int64_t k = 0; k < K; k += 32) _mm512_storeu_si512(a + k, bf16x32(x + k, K - k, g.relu));
      a += K;
    }
  }
}

#define HVR_AVX512F __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq")))

// The epilogue on a tile's accumulators, in place: bias, addend, accumulation into Y, activation.
// The tile then stores them (f32, or bf16 where asked). Inlined into both tiles (its ISA is a
// subset of theirs).
template <int MR, int NV, bool Bf16Kernel>
HVR_AVX512F inline void finish(__m512 (&acc)[MR][NV], __mmask16 (&mk)[NV], int64_t m0, int64_t n0,
                               int64_t N, const float* Y, int64_t ldy, const GemmEpilogue& e) {
  __m512 b[NV];
  for (int v = 0; v < NV; ++v) {
    const int64_t n = n0 + 16 * v;
    mk[v] = n + 16 <= N ? __mmask16(0xffff) : __mmask16((1u << (N - n)) - 1);
    b[v] = e.bias ? _mm512_maskz_loadu_ps(mk[v], e.bias + n) : _mm512_setzero_ps();
  }
  for (int r = 0; r < MR; ++r) {
    const int64_t i = m0 + r;
    const float* add =
        e.addend ? e.addend + (e.addRows ? int64_t(e.addRows[i]) : i % e.addPeriod) * e.ldAdd + n0
                 : nullptr;
    const float* yp = e.accumulate ? Y + i * ldy + n0 : nullptr;
    for (int v = 0; v < NV; ++v) {
      __m512 y = _mm512_add_ps(acc[r][v], b[v]);
      if (add) y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(mk[v], add + 16 * v));
      if (yp) y = _mm512_add_ps(y, _mm512_maskz_loadu_ps(mk[v], yp + 16 * v));
      if (e.act == Act::Relu)
        y = _mm512_max_ps(y, _mm512_setzero_ps());
      else if (e.act == Act::Softplus100)
        y = Bf16Kernel ? simd::softplus100x16Deg2Sparse(y) : simd::softplus100x16Sparse(y);
      acc[r][v] = y;
    }
  }
}

// The full 6 x 64 tiles' epilogue on one row's 4 vectors, in place, its choices fixed at compile
// time (Flags: bit 0 bias, 1 addend, 2 accumulate, 4-5 activation; bit 3, bf16 output, is the
// caller's store). Shared by tileFull and tileFullF32, which store the row right after (the
// accumulators stay in registers).
template <int Flags, bool Bf16Kernel>
HVR_AVX512F inline void finishFullRow(__m512 (&y)[4], int64_t i, int64_t n0, const float* Y,
                                      int64_t ldy, const GemmEpilogue& e) {
  constexpr bool kBias = Flags & 1, kAdd = Flags & 2, kAcc = Flags & 4;
  constexpr int kAct = (Flags >> 4) & 3;  // 0 none, 1 relu, 2 softplus
  const float* add =
      kAdd ? e.addend + (e.addRows ? int64_t(e.addRows[i]) : i % e.addPeriod) * e.ldAdd + n0
           : nullptr;
  for (int v = 0; v < 4; ++v) {
    __m512 x =
        _mm512_add_ps(y[v], kBias ? _mm512_loadu_ps(e.bias + n0 + 16 * v) : _mm512_setzero_ps());
    if constexpr (kAdd) x = _mm512_add_ps(x, _mm512_loadu_ps(add + 16 * v));
    if constexpr (kAcc) x = _mm512_add_ps(x, _mm512_loadu_ps(Y + i * ldy + n0 + 16 * v));
    if constexpr (kAct == 1)
      x = _mm512_max_ps(x, _mm512_setzero_ps());
    else if constexpr (kAct == 2)
      x = Bf16Kernel ? simd::softplus100x16Deg2Sparse(x) : simd::softplus100x16Sparse(x);
    y[v] = x;
  }
}

// A bf16 tile's accumulators through the epilogue and out (f32, or bf16 where asked): the runtime
// epilogue for edge tiles, and the one fixed at compile time for full 6 x 64 tiles, each row
// finished and stored before the next so the accumulators stay in registers.
template <int MR, int NV>
HVR_AVX512BF16 __attribute__((always_inline)) inline void finishStore(__m512 (&acc)[MR][NV],
                                                                      int64_t m0, int64_t n0,
                                                                      int64_t N, float* Y,
                                                                      int64_t ldy,
                                                                      const GemmEpilogue& e) {
  __mmask16 mk[NV];
  finish<MR, NV, true>(acc, mk, m0, n0, N, Y, ldy, e);
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v) {
      const int64_t i = m0 + r, n = n0 + 16 * v;
      if (e.outBf16)
        _mm256_mask_storeu_epi16(e.outBf16 + i * e.ldOut + n, mk[v],
                                 (__m256i)_mm512_cvtneps_pbh(acc[r][v]));
      else
        _mm512_mask_storeu_ps(Y + i * ldy + n, mk[v], acc[r][v]);
    }
}
template <int Flags>
HVR_AVX512BF16 __attribute__((always_inline)) inline void finishStoreFull(__m512 (&acc)[kMR][4],
                                                                          int64_t m0, int64_t n0,
                                                                          float* Y, int64_t ldy,
                                                                          const GemmEpilogue& e) {
  constexpr bool kBf16 = Flags & 8;
  for (int r = 0; r < kMR; ++r) {
    const int64_t i = m0 + r;
    finishFullRow<Flags, true>(acc[r], i, n0, Y, ldy, e);
    for (int v = 0; v < 4; ++v)
      if constexpr (kBf16)
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(e.outBf16 + i * e.ldOut + n0 + 16 * v),
                            (__m256i)_mm512_cvtneps_pbh(acc[r][v]));
      else
        _mm512_storeu_ps(Y + i * ldy + n0 + 16 * v, acc[r][v]);
  }
}

// The K loop of an MR x (16 NV) tile on bf16 pairs: acc = sum over pairs kp of A's pair (r, kp)
// broadcast times W's pair row kp (dpbf16: f32 accumulation). Its f32 twin kLoopF32 below cannot be
// one template with it: each must carry its own target attributes (the f32 kernels run where
// AVX512-BF16 is missing), and GCC inlines a function only into one with at least its features.
template <int MR, int NV>
HVR_AVX512BF16 __attribute__((always_inline)) inline void kLoopBf16(__m512 (&acc)[MR][NV],
                                                                    const uint32_t* A, int64_t lda,
                                                                    const uint16_t* W,
                                                                    int64_t wStride, int64_t KP) {
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int64_t kp = 0; kp < KP; ++kp) {
    __m512bh w[NV];
    for (int v = 0; v < NV; ++v) w[v] = (__m512bh)_mm512_loadu_si512(W + kp * wStride + 32 * v);
    for (int r = 0; r < MR; ++r) {
      const __m512bh a = (__m512bh)_mm512_set1_epi32(int(A[r * lda + kp]));
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_dpbf16_ps(acc[r][v], a, w[v]);
    }
  }
}

// One MR x (16 NV) tile: the K loop on bf16 pairs, then the epilogue in registers.
template <int MR, int NV>
HVR_AVX512BF16 void tile(const uint32_t* A, int64_t lda, const uint16_t* W, int64_t wStride,
                         int64_t KP, int64_t m0, int64_t n0, int64_t N, float* Y, int64_t ldy,
                         const GemmEpilogue& e) {
  __m512 acc[MR][NV];
  kLoopBf16<MR, NV>(acc, A, lda, W, wStride, KP);
  finishStore<MR, NV>(acc, m0, n0, N, Y, ldy, e);
}

// The full 6 x 64 tile with the epilogue's choices fixed at compile time (bit 0 bias, 1 addend, 2
// accumulate, 3 bf16 output, 4-5 activation): no branch inside the epilogue, and each row is
// finished and stored before the next, so the accumulators stay in registers. The same arithmetic
// as tile + finish in the same order (the same bytes).
template <int Flags>
HVR_AVX512BF16 void tileFull(const uint32_t* A, int64_t lda, const uint16_t* W, int64_t wStride,
                             int64_t KP, int64_t m0, int64_t n0, float* Y, int64_t ldy,
                             const GemmEpilogue& e) {
  __m512 acc[kMR][4];
  kLoopBf16<kMR, 4>(acc, A, lda, W, wStride, KP);
  finishStoreFull<Flags>(acc, m0, n0, Y, ldy, e);
}

// Direct sources: every source already bfloat16 with an even width, so the tiles read the pairs
// straight from the sources' rows (gathered through their row index, rectified in the register:
// ReLU as a signed 16-bit max is exact on bfloat16 bit patterns) instead of from a converted copy.
// The same values in the same order as convertRows + tile: the same bytes.
constexpr int kMaxSources = 4;
struct DirectSrc {
  const uint16_t* p[kMR];
  int64_t KP;
  bool relu;
};

template <int MR, int NV, bool Relu>
HVR_AVX512BF16 __attribute__((always_inline)) inline void kLoopDirect(__m512 (&acc)[MR][NV],
                                                                      const DirectSrc& d,
                                                                      const uint16_t*& W,
                                                                      int64_t wStride) {
  const __m512i zero = _mm512_setzero_si512();
  for (int64_t kp = 0; kp < d.KP; ++kp) {
    __m512bh w[NV];
    for (int v = 0; v < NV; ++v) w[v] = (__m512bh)_mm512_loadu_si512(W + kp * wStride + 32 * v);
    for (int r = 0; r < MR; ++r) {
      int32_t x;
      std::memcpy(&x, d.p[r] + 2 * kp, sizeof x);
      __m512i a = _mm512_set1_epi32(x);
      if constexpr (Relu) a = _mm512_max_epi16(a, zero);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_dpbf16_ps(acc[r][v], (__m512bh)a, w[v]);
    }
  }
  W += d.KP * wStride;
}

template <int MR, int NV>
HVR_AVX512BF16 __attribute__((always_inline)) inline void kDirect(__m512 (&acc)[MR][NV],
                                                                  const DirectSrc* ds, int nsrc,
                                                                  const uint16_t* W,
                                                                  int64_t wStride) {
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int s = 0; s < nsrc; ++s)
    if (ds[s].relu)
      kLoopDirect<MR, NV, true>(acc, ds[s], W, wStride);
    else
      kLoopDirect<MR, NV, false>(acc, ds[s], W, wStride);
}

template <int MR, int NV>
HVR_AVX512BF16 void tileDirect(const DirectSrc* ds, int nsrc, const uint16_t* W, int64_t wStride,
                               int64_t m0, int64_t n0, int64_t N, float* Y, int64_t ldy,
                               const GemmEpilogue& e) {
  __m512 acc[MR][NV];
  kDirect<MR, NV>(acc, ds, nsrc, W, wStride);
  finishStore<MR, NV>(acc, m0, n0, N, Y, ldy, e);
}

template <int Flags>
HVR_AVX512BF16 void tileFullDirect(const DirectSrc* ds, int nsrc, const uint16_t* W,
                                   int64_t wStride, int64_t m0, int64_t n0, float* Y, int64_t ldy,
                                   const GemmEpilogue& e) {
  __m512 acc[kMR][4];
  kDirect<kMR, 4>(acc, ds, nsrc, W, wStride);
  finishStoreFull<Flags>(acc, m0, n0, Y, ldy, e);
}

template <int... F>
constexpr auto fullTableDirect(std::integer_sequence<int, F...>) {
  return std::array<decltype(&tileFullDirect<0>), sizeof...(F)>{&tileFullDirect<F>...};
}

template <int... F>
constexpr auto fullTable(std::integer_sequence<int, F...>) {
  return std::array<decltype(&tileFull<0>), sizeof...(F)>{&tileFull<F>...};
}

int fullFlags(const GemmEpilogue& e) {
  const int act = e.act == Act::Relu ? 1 : e.act == Act::Softplus100 ? 2 : 0;
  return (e.bias ? 1 : 0) | (e.addend ? 2 : 0) | (e.accumulate ? 4 : 0) | (e.outBf16 ? 8 : 0) |
         (act << 4);
}

// f32: tile rows of the sources copied (rectified where asked) into a local buffer.
HVR_AVX512F void packRowsF32(const GemmSource* src, int nsrc, int64_t m0, int rows, float* A,
                             int64_t lda) {
  for (int r = 0; r < rows; ++r) {
    float* a = A + r * lda;
    for (int s = 0; s < nsrc; ++s) {
      const GemmSource& g = src[s];
      const float* x = g.X + (g.rows ? int64_t(g.rows[m0 + r]) : m0 + r) * g.ldx;
      for (int64_t k = 0; k < g.K; k += 16) {
        const int64_t rem = g.K - k;
        const __mmask16 km = rem >= 16 ? __mmask16(0xffff) : __mmask16((1u << rem) - 1);
        __m512 v = _mm512_maskz_loadu_ps(km, x + k);
        if (g.relu) v = _mm512_max_ps(v, _mm512_setzero_ps());
        _mm512_storeu_ps(a + k, v);
      }
      a += g.K;
    }
  }
}

// The f32 K loop (broadcast FMA) of an MR x (16 NV) tile: kLoopBf16's twin.
template <int MR, int NV>
HVR_AVX512F __attribute__((always_inline)) inline void kLoopF32(__m512 (&acc)[MR][NV],
                                                                const float* A, int64_t lda,
                                                                const float* W, int64_t wStride,
                                                                int64_t K) {
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_setzero_ps();
  for (int64_t k = 0; k < K; ++k) {
    __m512 w[NV];
    for (int v = 0; v < NV; ++v) w[v] = _mm512_loadu_ps(W + k * wStride + 16 * v);
    for (int r = 0; r < MR; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * lda + k]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(a, w[v], acc[r][v]);
    }
  }
}

// One MR x (16 NV) f32 tile: the K loop, then the same epilogue (f32 output only).
template <int MR, int NV>
HVR_AVX512F void tileF32(const float* A, int64_t lda, const float* W, int64_t wStride, int64_t K,
                         int64_t m0, int64_t n0, int64_t N, float* Y, int64_t ldy,
                         const GemmEpilogue& e) {
  __m512 acc[MR][NV];
  kLoopF32<MR, NV>(acc, A, lda, W, wStride, K);
  __mmask16 mk[NV];
  finish<MR, NV, false>(acc, mk, m0, n0, N, Y, ldy, e);
  for (int r = 0; r < MR; ++r)
    for (int v = 0; v < NV; ++v)
      _mm512_mask_storeu_ps(Y + (m0 + r) * ldy + n0 + 16 * v, mk[v], acc[r][v]);
}

// The f32 twin of tileFull (f32 output only, as tileF32; the same epilogue).
template <int Flags>
HVR_AVX512F void tileFullF32(const float* A, int64_t lda, const float* W, int64_t wStride,
                             int64_t K, int64_t m0, int64_t n0, float* Y, int64_t ldy,
                             const GemmEpilogue& e) {
  __m512 acc[kMR][4];
  kLoopF32<kMR, 4>(acc, A, lda, W, wStride, K);
  for (int r = 0; r < kMR; ++r) {
    const int64_t i = m0 + r;
    finishFullRow<Flags, false>(acc[r], i, n0, Y, ldy, e);
    for (int v = 0; v < 4; ++v) _mm512_storeu_ps(Y + i * ldy + n0 + 16 * v, acc[r][v]);
  }
}

template <int... F>
constexpr auto fullTableF32(std::integer_sequence<int, F...>) {
  return std::array<decltype(&tileFullF32<0>), sizeof...(F)>{
      &tileFullF32<(F & 7) | ((F & 24) << 1)>...};
}

HVR_AVX512BF16 inline __m512 bf16Lanes(__m256i v) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(v), 16));
}

#pragma GCC diagnostic pop

// Tile kernels by rows (1..kMR) and 16-column vectors (1..4), one table per element type.
template <int MR, int NV>
struct TileBf16 {
  static constexpr auto fn = &tile<MR, NV>;
};
template <int MR, int NV>
struct TileF32 {
  static constexpr auto fn = &tileF32<MR, NV>;
};
template <int MR, int NV>
struct TileDirect {
  static constexpr auto fn = &tileDirect<MR, NV>;
};
template <template <int, int> class T, int... I>
constexpr auto tileTable(std::integer_sequence<int, I...>) {
  return std::array<decltype(T<1, 1>::fn), sizeof...(I)>{T<I / 4 + 1, I % 4 + 1>::fn...};
}
template <template <int, int> class T>
auto pickTile(int mr, int nv) {
  static constexpr auto table = tileTable<T>(std::make_integer_sequence<int, kMR * 4>{});
  return table[size_t((mr - 1) * 4 + (nv - 1))];
}

}  // namespace

void gemmF32Avx512(const GemmSource* src, int nsrc, int64_t M, const PackedF32& W, int64_t r0,
                   float* Y, int64_t ldy, const GemmEpilogue& e) {
  int64_t K = 0;
  for (int s = 0; s < nsrc; ++s) K += src[s].K;
  const bool direct = nsrc == 1 && !src[0].relu && !src[0].rows && !src[0].Xb;
  const int64_t lda = direct ? src[0].ldx : (K + 15) / 16 * 16;
  alignas(64) float A[kMR * kMaxK];
  const float* Wb = W.w.data() + r0 * W.Npad;
  // (f32 output only: flags bits 0-2 and the activation; index = bits 0-2 | act << 3)
  static constexpr auto kFull = fullTableF32(std::make_integer_sequence<int, 32>{});
  const int fl = fullFlags(e);
  const auto full = kFull[size_t((fl & 7) | ((fl >> 4) << 3))];
  for (int64_t m0 = 0; m0 < M; m0 += kMR) {
    const int mr = int(std::min<int64_t>(kMR, M - m0));
    const float* At = A;
    if (direct)
      At = src[0].X + m0 * src[0].ldx;
    else
      packRowsF32(src, nsrc, m0, mr, A, lda);
    for (int64_t n0 = 0; n0 < W.N; n0 += 64) {
      const int nv = int(std::min<int64_t>(4, (W.Npad - n0) / 16));
      if (mr == kMR && n0 + 64 <= W.N)
        full(At, lda, Wb + n0, W.Npad, K, m0, n0, Y, ldy, e);
      else
        pickTile<TileF32>(mr, nv)(At, lda, Wb + n0, W.Npad, K, m0, n0, W.N, Y, ldy, e);
    }
  }
}

void gemmBf16Avx512(const GemmSource* src, int nsrc, int64_t M, const PackedBf16& W, int64_t r0,
                    float* Y, int64_t ldy, const GemmEpilogue& e) {
  int64_t K = 0;
  for (int s = 0; s < nsrc; ++s) K += src[s].K;
  const int64_t KP = (K + 1) / 2, lda = (K + 31) / 32 * 16, wStride = W.Npad * 2;
  const uint16_t* Wb = W.w.data() + (r0 / 2) * wStride;
  bool direct = nsrc <= kMaxSources;
  for (int s = 0; s < nsrc; ++s) direct = direct && src[s].Xb && src[s].K % 2 == 0;
  if (direct) {
    static constexpr auto kFullD = fullTableDirect(std::make_integer_sequence<int, 64>{});
    const auto full = kFullD[size_t(fullFlags(e))];
    DirectSrc ds[kMaxSources];
    for (int64_t m0 = 0; m0 < M; m0 += kMR) {
      const int mr = int(std::min<int64_t>(kMR, M - m0));
      for (int s = 0; s < nsrc; ++s) {
        const GemmSource& g = src[s];
        ds[s].KP = g.K / 2;
        ds[s].relu = g.relu;
        for (int r = 0; r < mr; ++r)
          ds[s].p[r] = g.Xb + (g.rows ? int64_t(g.rows[m0 + r]) : m0 + r) * g.ldx;
      }
      for (int64_t n0 = 0; n0 < W.N; n0 += 64) {
        const int nv = int(std::min<int64_t>(4, (W.Npad - n0) / 16));
        if (mr == kMR && n0 + 64 <= W.N)
          full(ds, nsrc, Wb + n0 * 2, wStride, m0, n0, Y, ldy, e);
        else
          pickTile<TileDirect>(mr, nv)(ds, nsrc, Wb + n0 * 2, wStride, m0, n0, W.N, Y, ldy, e);
      }
    }
    return;
  }
  alignas(64) uint32_t A[kMR * (kMaxK / 2)];
  static constexpr auto kFull = fullTable(std::make_integer_sequence<int, 64>{});
  const auto full = kFull[size_t(fullFlags(e))];
  for (int64_t m0 = 0; m0 < M; m0 += kMR) {
    const int mr = int(std::min<int64_t>(kMR, M - m0));
    convertRows(src, nsrc, m0, mr, A, lda);
    for (int64_t n0 = 0; n0 < W.N; n0 += 64) {
      const int nv = int(std::min<int64_t>(4, (W.Npad - n0) / 16));
      if (mr == kMR && n0 + 64 <= W.N)
        full(A, lda, Wb + n0 * 2, wStride, KP, m0, n0, Y, ldy, e);
      else
        pickTile<TileBf16>(mr, nv)(A, lda, Wb + n0 * 2, wStride, KP, m0, n0, W.N, Y, ldy, e);
    }
  }
}

HVR_AVX512BF16 void toBf16Avx512(const float* x, int64_t n, uint16_t* y) {
  for (int64_t k = 0; k < n; k += 32) {
    const int64_t rem = n - k;
    _mm512_mask_storeu_epi16(y + k,
                             rem >= 32 ? __mmask32(0xffffffffu) : __mmask32((1ull << rem) - 1),
                             bf16x32(x + k, rem, false));
  }
}

HVR_AVX512F void softplus100Deg2Avx512(float* x, int64_t n) {
  for (int64_t i = 0; i < n; i += 16) {
    const __mmask16 k = n - i >= 16 ? __mmask16(0xffff) : __mmask16((1u << (n - i)) - 1);
    _mm512_mask_storeu_ps(x + i, k, simd::softplus100x16Deg2(_mm512_maskz_loadu_ps(k, x + i)));
  }
}

#pragma GCC diagnostic push
#ifndef __clang__  // a GCC-only warning (clang, used for the fuzz builds, does not know it)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
HVR_AVX512BF16 void maxPairsBf16Avx512(const uint16_t* h, const int32_t* rows, int64_t M, int64_t C,
                                       uint16_t* P) {
  for (int64_t m = 0; m < M; ++m) {
    const uint16_t* ha = h + (rows ? int64_t(rows[m]) : m) * C;
    const uint16_t* hb = h + (rows ? int64_t(rows[M + m]) : M + m) * C;
    uint16_t* pm = P + m * C;
    for (int64_t j = 0; j < C; j += 16) {
      const __mmask16 k = C - j >= 16 ? __mmask16(0xffff) : __mmask16((1u << (C - j)) - 1);
      const __m256i a = _mm256_maskz_loadu_epi16(k, ha + j),
                    b = _mm256_maskz_loadu_epi16(k, hb + j);
      const __mmask16 ge = _mm512_cmp_ps_mask(bf16Lanes(a), bf16Lanes(b), _CMP_GE_OQ);
      _mm256_mask_storeu_epi16(pm + j, k, _mm256_mask_blend_epi16(ge, b, a));
    }
  }
}
#pragma GCC diagnostic pop

}  // namespace hvr::kern::detail
