// hvr's own AVX512-BF16 GEMM for the networks' narrow layers (K, N = 64..256, M = a few hundred
// rows): Y (M x N) = epilogue(bf16(X) * bf16(W)) with f32 accumulation (vdpbf16ps), the input
// conversion, the bias, a second addend, the accumulation into Y and the activation (ReLU or
// softplus(beta=100)) done in registers on each 6-row tile, so a layer is one pass over its input
// and one over its output and no call builds or looks up a library primitive. Internal to kernels/
// (gemm.cpp dispatches to it only when the CPU has AVX512-BF16 and HVR_ISA_MAX allows it). No I/O,
// no logging.
#pragma once
#include <cstdint>
#include <vector>

#include "kernels/gemm.h"

namespace hvr::kern::detail {

// A Dense's weights in the kernel's layout: row pairs interleaved per column, i.e. element
// [(kp * Npad + n) * 2 + j] = bf16(Wt[2 kp + j, n]); rows padded to an even count and columns to a
// multiple of 16 with zeros.
struct PackedBf16 {
  int64_t rows = 0, N = 0, Npad = 0;
  std::vector<uint16_t> w;
};
PackedBf16 packBf16(const Dense& L);

// f32 weights padded to a multiple of 16 columns: element [r * Npad + n] = Wt[r, n].
struct PackedF32 {
  int64_t rows = 0, N = 0, Npad = 0;
  std::vector<float> w;
};
PackedF32 packF32(const Dense& L);

// Y = act([sources] * W[r0 : r0 + K, :] + bias + addend + (Y)), K the sources' total. r0 must be
// even, K <= 1024, every source but the last a multiple of 32 wide.
constexpr int64_t kMaxK = 1024;
void gemmBf16Avx512(const GemmSource* src, int nsrc, int64_t M, const PackedBf16& W, int64_t r0,
                    float* Y, int64_t ldy, const GemmEpilogue& e);

// The same on AVX-512F in f32 (broadcast FMA; f32 sources only, no bf16 output; any r0).
void gemmF32Avx512(const GemmSource* src, int nsrc, int64_t M, const PackedF32& W, int64_t r0,
                   float* Y, int64_t ldy, const GemmEpilogue& e);

// P[m] = max(h[row a of m], h[row b of m]) over C-wide bfloat16 rows (exact: compared as f32, ties
// keep the a value), a = rows[m] (or m), b = rows[M + m] (or M + m). The bf16 kernel's softplus
// (kernels/softplus_avx512.h, softplus100x16Deg2) on n values, for its test.
void softplus100Deg2Avx512(float* x, int64_t n);
// y[i] = bf16(x[i]), rounded as gemmBf16Avx512 rounds its f32 sources (vcvtne2ps2bf16).
void toBf16Avx512(const float* x, int64_t n, uint16_t* y);
void maxPairsBf16Avx512(const uint16_t* h, const int32_t* rows, int64_t M, int64_t C, uint16_t* P);

}  // namespace hvr::kern::detail
