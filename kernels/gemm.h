// The GEMM behind every batched layer: Y (M x N) (+)= X (M x K) W[r0 : r0 + K, :] (+ b), W a
// Dense's (in x out) weight. Backends: oneDNN matmul primitives (JIT-compiled for the CPU at run
// time: AVX2, AVX-512, AVX512-BF16, AMX; one primitive per layer shape and thread, reused), hvr's
// own AVX512-BF16 kernel (kernels/gemm_avx512: conversion, bias, addend, accumulation and
// activation fused; bf16 only), or Eigen (the compiled x86-64-v3 baseline; the scalar oracle's
// backend). Precision bf16 rounds X and W to bfloat16 and accumulates and writes in f32. The
// backend and precision are per thread (GemmScope), so a render chooses them for its own tiles. No
// I/O, no logging.
#pragma once
#include <cstdint>
#include <string>

#include "kernels/bf16.h"
#include "kernels/mlp.h"

namespace hvr::kern {

enum class Precision : uint8_t { F32, BF16 };
inline const char* precisionName(Precision p) { return p == Precision::BF16 ? "bf16" : "f32"; }
enum class GemmBackend : uint8_t { Eigen, Dnnl, Hvr };
// Activation applied to the output (ReLU fused into the oneDNN primitive as a post-op; softplus
// with beta = 100 applied after it by kernels/mlp's vectorised softplus100InPlace).
enum class Act : uint8_t { None, Relu, Softplus100 };

struct GemmConfig {
  GemmBackend backend = GemmBackend::Dnnl;
  Precision precision = Precision::F32;
};

// The calling thread's configuration defaults to oneDNN when built with it, f32.
// Sets the calling thread's configuration for its lifetime and restores the previous one.
class GemmScope {
 public:
  explicit GemmScope(GemmConfig c);
  ~GemmScope();
  GemmScope(const GemmScope&) = delete;
  GemmScope& operator=(const GemmScope&) = delete;

 private:
  GemmConfig prev_;
};

// Whether oneDNN is built in; the ISA it dispatches to ("avx512_core_bf16", ... or "eigen-avx2");
// whether it has native bf16 (AVX512-BF16 or AMX). HVR_ISA_MAX (avx2, avx512, avx512_bf16, amx)
// caps the ISA; it is read once, before the first GEMM.
bool dnnlAvailable();
// hvr's own vector kernels (softplus, bf16 rounding): whether they may use AVX-512F / AVX512-BF16
// here, i.e. the CPU has it and HVR_ISA_MAX does not cap below it.
bool isaAtLeastAvx512();
bool isaHasAvx512Bf16();
std::string gemmIsa();
bool nativeBf16();
// Short description of a configuration, e.g. "onednn f32 avx512_core" or "hvr bf16 avx512_bf16".
std::string describe(GemmConfig c);
// The fastest backend here for a precision: hvr's kernels for bf16 on AVX512-BF16 without AMX (with
// AMX, oneDNN's AMX tiles) and for f32 on AVX-512 (unless HVR_GEMM=onednn), else oneDNN when built
// in, else Eigen. Hvr requested where it cannot run runs oneDNN (or Eigen).
GemmBackend bestBackend(Precision p);

// Y (M x N, row stride ldy) = act(X (M x K, row stride ldx) * L.Wt[r0 : r0 + K, :] (+ bias[N]) (+ Y
// when accumulate)). bias may be null.
void gemm(const float* X, int64_t M, int64_t K, int64_t ldx, const Dense& L, int64_t r0, float* Y,
          int64_t ldy, bool accumulate, const float* bias, Act act = Act::None);

// What a layer does around its product, fused into hvr's kernel and emulated by the other backends:
// Y = act(X W[r0 : r0 + K, :] + bias + addend[(i % addPeriod) rows] + (Y when accumulate)).
struct GemmEpilogue {
  const float* bias = nullptr;  // [N] or null
  // row i adds addend[a * ldAdd : + N], a = addRows ? addRows[i] : i % addPeriod
  const float* addend = nullptr;
  int64_t ldAdd = 0, addPeriod = 1;
  const int32_t* addRows = nullptr;
  bool accumulate = false;
  Act act = Act::None;
  // When set, the result is stored rounded to bfloat16 here (row stride ldOut) instead of into Y,
  // for a next layer that would round it anyway; accumulate must then be false.
  uint16_t* outBf16 = nullptr;
  int64_t ldOut = 0;
};
// One block of input columns: row i of it is X (or Xb, bfloat16 values) + (rows ? rows[i] : i) *
// ldx, K wide, rectified first when relu. Several sources side by side form the product's input row
// (each but the last K % 32 == 0).
struct GemmSource {
  const float* X = nullptr;
  int64_t K = 0, ldx = 0;
  bool relu = false;
  const int32_t* rows = nullptr;
  const uint16_t* Xb = nullptr;
};
void gemmEx(const GemmSource* src, int nsrc, int64_t M, const Dense& L, int64_t r0, float* Y,
            int64_t ldy, const GemmEpilogue& e);
// Whether the calling thread's products run hvr's fused kernel (its configuration is Hvr + bf16 and
// the CPU has AVX512-BF16): callers may then lay out their layers for it (sources side by side,
// addends).
bool hvrKernelActive();

// Eigen-matrix conveniences: Y = act(X W + L.b) (Y resized), and Y (=|+=) act(X W[r0 : r0 +
// X.cols(), :] + bias).
void matmul(const RowMat& X, const Dense& L, RowMat& Y, Act act = Act::None);
void matmulRows(const RowMat& X, const Dense& L, int64_t r0, RowMat& Y, bool accumulate,
                const float* bias, Act act = Act::None);

// The calling thread's sustained GEMM rate in GFLOP/s for Y (M x N) = X (M x K) W with the given
// configuration: repeated products for at least minMs (after one warm-up), the figure the
// benchmarks state efficiency against.
double measureGemmGflops(GemmConfig c, int M, int K, int N, double minMs = 150);

}  // namespace hvr::kern
