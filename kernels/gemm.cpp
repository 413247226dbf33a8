// GEMM dispatch: the ISA level (HVR_ISA_MAX cap), the backend choice per precision (hvr's AVX-512
// kernels, oneDNN matmul primitives cached per shape and thread, Eigen), packed-weight caches and
// the peak measurement hvr bench reports. Why one file of ~410 lines: one dispatcher and its
// caches.
#include "kernels/gemm.h"

#include "kernels/gemm_avx512.h"

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <tuple>
#include <unordered_map>
#include <vector>

#ifdef HVR_HAVE_DNNL
#include <immintrin.h>
#include <oneapi/dnnl/dnnl.hpp>
extern "C" void omp_set_num_threads(int);
#endif

namespace hvr::kern {

namespace {
// Default: hvr's kernels where they run (they fall back to oneDNN, or Eigen, where they do not).
thread_local GemmConfig tlConfig{GemmBackend::Hvr, Precision::F32};

bool forceDnnl() {
  static const bool force = [] {
    const char* v = std::getenv("HVR_GEMM");
    return v && std::string(v) == "onednn";
  }();
  return force;
}

void eigenGemm(const float* X, int64_t M, int64_t K, int64_t ldx, const Dense& L, int64_t r0,
               float* Y, int64_t ldy, bool acc, const float* bias, Act act) {
  using Stride = Eigen::OuterStride<>;
  const int64_t N = L.out();
  Eigen::Map<const RowMat, 0, Stride> x(X, M, K, Stride(ldx));
  Eigen::Map<RowMat, 0, Stride> y(Y, M, N, Stride(ldy));
  const auto w = L.Wt.middleRows(r0, K);
  if (acc)
    y.noalias() += x * w;
  else
    y.noalias() = x * w;
  if (bias) y.rowwise() += Eigen::Map<const RowVec>(bias, N);
  if (act == Act::Relu) y = y.cwiseMax(0.f);
  if (act == Act::Softplus100)
    for (int64_t i = 0; i < M; ++i) softplus100InPlace(Y + i * ldy, N);
}

// HVR_ISA_MAX, read once for oneDNN and hvr's own kernels alike: 0 avx2, 1 avx512, 2 avx512_bf16,
// 3 amx, 4 unset (or a value not among these: no cap).
int isaCapLevel() {
  static const int level = [] {
    const char* cap = std::getenv("HVR_ISA_MAX");
    const std::string v = cap ? cap : "";
    return v == "avx2" ? 0 : v == "avx512" ? 1 : v == "avx512_bf16" ? 2 : v == "amx" ? 3 : 4;
  }();
  return level;
}

}  // namespace

bool isaAtLeastAvx512() {
  static const bool ok = isaCapLevel() >= 1 && __builtin_cpu_supports("avx512f") &&
                         __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl");
  return ok;
}
bool isaHasAvx512Bf16() {
  static const bool ok =
      isaCapLevel() >= 2 && isaAtLeastAvx512() && __builtin_cpu_supports("avx512bf16");
  return ok;
}

GemmScope::GemmScope(GemmConfig c) : prev_(tlConfig) {
  if (c.backend == GemmBackend::Dnnl && !dnnlAvailable()) c.backend = GemmBackend::Eigen;
  tlConfig = c;
}
GemmScope::~GemmScope() { tlConfig = prev_; }

#ifdef HVR_HAVE_DNNL
namespace {

struct DnnlState {
  dnnl::engine eng{dnnl::engine::kind::cpu, 0};
  std::string isa;
  bool bf16 = false;
};

DnnlState& state() {
  static DnnlState* s = [] {
    static const dnnl_cpu_isa_t kCap[] = {dnnl_cpu_isa_avx2, dnnl_cpu_isa_avx512_core,
                                          dnnl_cpu_isa_avx512_core_bf16,
                                          dnnl_cpu_isa_avx512_core_amx};
    if (isaCapLevel() < 4) dnnl_set_max_cpu_isa(kCap[isaCapLevel()]);
    auto* st = new DnnlState;
    const dnnl_cpu_isa_t e = dnnl_get_effective_cpu_isa();
    switch (e) {
      case dnnl_cpu_isa_avx2: st->isa = "avx2"; break;
      case dnnl_cpu_isa_avx2_vnni: st->isa = "avx2_vnni"; break;
      case dnnl_cpu_isa_avx512_core: st->isa = "avx512_core"; break;
      case dnnl_cpu_isa_avx512_core_vnni: st->isa = "avx512_core_vnni"; break;
      case dnnl_cpu_isa_avx512_core_bf16: st->isa = "avx512_core_bf16"; break;
      case dnnl_cpu_isa_avx512_core_amx: st->isa = "avx512_core_amx"; break;
      default: st->isa = "isa-" + std::to_string(int(e)); break;
    }
    st->bf16 = (int(e) & int(dnnl_cpu_isa_avx512_core_bf16)) == int(dnnl_cpu_isa_avx512_core_bf16);
    return st;
  }();
  return *s;
}

// Per thread: primitives by (dtype, K, N, ldx, ldy, accumulate, bias, ReLU), a stream, bf16
// scratch. Weights are row-major (K x N) slices of a Dense's Wt, so their row stride is N.
struct Key {
  int dt;
  int64_t K, N, ldx, ldy;
  bool acc, bias, relu;
  bool operator<(const Key& o) const {
    return std::tie(dt, K, N, ldx, ldy, acc, bias, relu) <
           std::tie(o.dt, o.K, o.N, o.ldx, o.ldy, o.acc, o.bias, o.relu);
  }
};
struct ThreadDnnl {
  std::unique_ptr<dnnl::stream> strm;
  std::map<Key, dnnl::matmul> prims;
  std::vector<uint16_t> xb;
};
thread_local ThreadDnnl tl;

std::mutex gBf16Mutex;

// Round to nearest even with AVX512-BF16 (the same result as the integer rounding below for normal
// numbers; denormals become zero).
#pragma GCC diagnostic push
#ifndef __clang__  // a GCC-only warning (clang, used for the fuzz builds, does not know it)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
__attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16"))) void toBf16Avx512(const float* src,
                                                                                  uint16_t* dst,
                                                                                  int64_t n) {
  int64_t k = 0;
  for (; k + 16 <= n; k += 16)
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(dst + k),
                        (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(src + k)));
  if (k < n) {
    const __mmask16 m = __mmask16((1u << (n - k)) - 1);
    _mm256_mask_storeu_epi16(dst + k, m,
                             (__m256i)_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(m, src + k)));
  }
}
#pragma GCC diagnostic pop

const uint16_t* bf16Weights(const Dense& L) {
  std::lock_guard<std::mutex> g(gBf16Mutex);
  if (L.WtBf16.size() != size_t(L.Wt.size())) {
    L.WtBf16.resize(size_t(L.Wt.size()));
    for (Eigen::Index i = 0; i < L.Wt.size(); ++i) L.WtBf16[size_t(i)] = toBf16(L.Wt.data()[i]);
  }
  return L.WtBf16.data();
}

void dnnlGemm(const float* X, int64_t M, int64_t K, int64_t ldx, const Dense& L, int64_t r0,
              float* Y, int64_t ldy, bool acc, const float* biasPtr, Act act, Precision prec) {
  using namespace dnnl;
  DnnlState& st = state();
  if (!tl.strm) {
    omp_set_num_threads(1);  // one oneDNN thread per TBB worker: the tiles are the parallelism
    tl.strm = std::make_unique<stream>(st.eng);
  }
  const bool bf = prec == Precision::BF16 && st.bf16;
  const int64_t N = L.out(), ldw = N;
  const bool bias = biasPtr != nullptr;
  const Key key{bf ? 1 : 0, K, N, ldx, ldy, acc, bias, act == Act::Relu};
  auto it = tl.prims.find(key);
  if (it == tl.prims.end()) {
    const auto xdt = bf ? memory::data_type::bf16 : memory::data_type::f32;
    const int64_t xld = bf ? K : ldx;
    memory::desc xmd({DNNL_RUNTIME_DIM_VAL, K}, xdt, memory::dims{xld, 1});
    memory::desc wmd({K, N}, xdt, memory::dims{ldw, 1});
    memory::desc ymd({DNNL_RUNTIME_DIM_VAL, N}, memory::data_type::f32, memory::dims{ldy, 1});
    primitive_attr attr;
    post_ops po;
    if (acc) po.append_sum(1.f);
    if (act == Act::Relu) po.append_eltwise(1.f, algorithm::eltwise_relu, 0.f, 0.f);
    // Softplus(beta=100) is not fused: oneDNN 2.6's soft_relu has no beta, and neither a chain of
    // linear/soft_relu post-ops nor an output scale reproduced it (tested); it runs after the GEMM.
    attr.set_post_ops(po);
    dnnl::matmul::desc d =
        bias ? dnnl::matmul::desc(
                   xmd, wmd, memory::desc({1, N}, memory::data_type::f32, memory::format_tag::ab),
                   ymd)
             : dnnl::matmul::desc(xmd, wmd, ymd);
    it = tl.prims.emplace(key, dnnl::matmul(dnnl::matmul::primitive_desc(d, attr, st.eng))).first;
  }
  const auto xdt = bf ? memory::data_type::bf16 : memory::data_type::f32;
  const void* xp = X;
  int64_t xld = ldx;
  if (bf) {
    tl.xb.resize(size_t(M * K));
    static const bool cvt = isaHasAvx512Bf16();
    for (int64_t i = 0; i < M; ++i) {
      const float* src = X + i * ldx;
      uint16_t* dst = tl.xb.data() + i * K;
      if (cvt) {
        toBf16Avx512(src, dst, K);
        continue;
      }
      for (int64_t k = 0; k < K;
           ++k) {  // round to nearest even (activations are finite); vectorises
        uint32_t u;
        std::memcpy(&u, src + k, 4);
        dst[k] = uint16_t((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
      }
    }
    xp = tl.xb.data();
    xld = K;
  }
  const void* wp = bf ? static_cast<const void*>(bf16Weights(L) + r0 * ldw)
                      : static_cast<const void*>(L.Wt.data() + r0 * ldw);
  memory xm({{M, K}, xdt, memory::dims{xld, 1}}, st.eng, const_cast<void*>(xp));
  memory wm({{K, N}, xdt, memory::dims{ldw, 1}}, st.eng, const_cast<void*>(wp));
  memory ym({{M, N}, memory::data_type::f32, memory::dims{ldy, 1}}, st.eng, Y);
  std::unordered_map<int, memory> args{
      {DNNL_ARG_SRC, xm}, {DNNL_ARG_WEIGHTS, wm}, {DNNL_ARG_DST, ym}};
  if (bias)
    args.emplace(DNNL_ARG_BIAS, memory({{1, N}, memory::data_type::f32, memory::format_tag::ab},
                                       st.eng, const_cast<float*>(biasPtr)));
  it->second.execute(*tl.strm, args);
  tl.strm->wait();
  if (act == Act::Softplus100)
    for (int64_t i = 0; i < M; ++i) softplus100InPlace(Y + i * ldy, N);
}

}  // namespace

bool dnnlAvailable() { return true; }
std::string gemmIsa() { return state().isa; }
bool nativeBf16() { return state().bf16; }
#else
bool dnnlAvailable() { return false; }
std::string gemmIsa() { return "eigen"; }
bool nativeBf16() { return false; }
#endif

std::string describe(GemmConfig c) {
  if (c.backend == GemmBackend::Hvr && !forceDnnl() && c.precision == Precision::BF16 &&
      isaHasAvx512Bf16())
    return "hvr bf16 avx512_bf16";
  if (c.backend == GemmBackend::Hvr && !forceDnnl() && c.precision == Precision::F32 &&
      isaAtLeastAvx512())
    return "hvr f32 avx512";
  if (c.backend == GemmBackend::Eigen || !dnnlAvailable()) return "eigen f32 x86-64-v3";
  const bool bf = c.precision == Precision::BF16 && nativeBf16();
  return std::string("onednn ") + precisionName(bf ? Precision::BF16 : Precision::F32) + " " +
         gemmIsa();
}

double measureGemmGflops(GemmConfig c, int M, int K, int N, double minMs) {
  const GemmScope scope(c);
  Dense L;
  L.Wt.resize(K, N);
  L.b = RowVec::Zero(N);
  RowMat X(M, K), Y(M, N);
  for (Eigen::Index i = 0; i < L.Wt.size(); ++i)
    L.Wt.data()[i] = float((i * 7919) % 1000) * 1e-3f - 0.5f;
  for (Eigen::Index i = 0; i < X.size(); ++i)
    X.data()[i] = float((i * 104729) % 1000) * 1e-3f - 0.5f;
  gemm(X.data(), M, K, K, L, 0, Y.data(), N, false,
       L.b.data());  // warm-up: primitive creation, bf16 weights
  using Clock = std::chrono::steady_clock;
  const auto t0 = Clock::now();
  int64_t reps = 0;
  double ms = 0;
  do {
    for (int r = 0; r < 8; ++r) gemm(X.data(), M, K, K, L, 0, Y.data(), N, false, L.b.data());
    reps += 8;
    ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  } while (ms < minMs);
  return 2.0 * double(M) * K * N * double(reps) / (ms * 1e6);
}

namespace {

std::mutex gPackMutex;
const detail::PackedBf16& packedBf16(const Dense& L) {
  std::lock_guard<std::mutex> g(gPackMutex);
  if (!L.packedBf16) L.packedBf16 = std::make_shared<const detail::PackedBf16>(detail::packBf16(L));
  return *L.packedBf16;
}

const detail::PackedF32& packedF32(const Dense& L) {
  std::lock_guard<std::mutex> g(gPackMutex);
  if (!L.packedF32) L.packedF32 = std::make_shared<const detail::PackedF32>(detail::packF32(L));
  return *L.packedF32;
}

bool hvrKernelRuns(const GemmConfig& c, int64_t K, int64_t r0) {
  return c.backend == GemmBackend::Hvr && c.precision == Precision::BF16 && !forceDnnl() &&
         isaHasAvx512Bf16() && r0 % 2 == 0 && K <= detail::kMaxK;
}
bool hvrF32Runs(const GemmConfig& c, int64_t K) {
  return c.backend == GemmBackend::Hvr && c.precision == Precision::F32 && !forceDnnl() &&
         isaAtLeastAvx512() && K <= detail::kMaxK;
}

void libraryGemm(const float* X, int64_t M, int64_t K, int64_t ldx, const Dense& L, int64_t r0,
                 float* Y, int64_t ldy, bool acc, const float* bias, Act act) {
#ifdef HVR_HAVE_DNNL
  if (tlConfig.backend != GemmBackend::Eigen)
    return dnnlGemm(X, M, K, ldx, L, r0, Y, ldy, acc, bias, act, tlConfig.precision);
#endif
  eigenGemm(X, M, K, ldx, L, r0, Y, ldy, acc, bias, act);
}

}  // namespace

GemmBackend bestBackend(Precision p) {
  // With AMX oneDNN's bf16 tiles outrun AVX512-BF16 several times over (1346 vs ~700 GFLOP/s on two
  // threads of the Intel kind): bf16 stays on oneDNN there.
  if (p == Precision::BF16 && gemmIsa() == "avx512_core_amx") return GemmBackend::Dnnl;
  if (!forceDnnl() &&
      ((p == Precision::BF16 && isaHasAvx512Bf16()) || (p == Precision::F32 && isaAtLeastAvx512())))
    return GemmBackend::Hvr;
  return dnnlAvailable() ? GemmBackend::Dnnl : GemmBackend::Eigen;
}

bool hvrKernelActive() { return hvrKernelRuns(tlConfig, 0, 0); }

void gemm(const float* X, int64_t M, int64_t K, int64_t ldx, const Dense& L, int64_t r0, float* Y,
          int64_t ldy, bool acc, const float* bias, Act act) {
  GemmEpilogue e;
  e.bias = bias;
  e.accumulate = acc;
  e.act = act;
  const GemmSource s{X, K, ldx, false, nullptr};
  gemmEx(&s, 1, M, L, r0, Y, ldy, e);
}

void gemmEx(const GemmSource* src, int nsrc, int64_t M, const Dense& L, int64_t r0, float* Y,
            int64_t ldy, const GemmEpilogue& e) {
  if (M <= 0) return;
  int64_t K = 0;
  bool aligned = true;
  for (int s = 0; s < nsrc; ++s) {
    K += src[s].K;
    if (s + 1 < nsrc && src[s].K % 32) aligned = false;
  }
  if (aligned && hvrKernelRuns(tlConfig, K, r0))
    return detail::gemmBf16Avx512(src, nsrc, M, packedBf16(L), r0, Y, ldy, e);
  bool f32Sources = true;
  for (int s = 0; s < nsrc; ++s) f32Sources = f32Sources && !src[s].Xb;
  if (aligned && f32Sources && !e.outBf16 && hvrF32Runs(tlConfig, K))
    return detail::gemmF32Avx512(src, nsrc, M, packedF32(L), r0, Y, ldy, e);
  // The other backends: the input row assembled, and the addend added, as passes of their own.
  thread_local std::vector<float> xin, yout;
  const float* x = src[0].X;
  int64_t lx = src[0].ldx;
  if (nsrc > 1 || src[0].relu || src[0].rows || src[0].Xb) {
    xin.resize(size_t(M * K));
    for (int64_t i = 0; i < M; ++i) {
      float* d = xin.data() + i * K;
      for (int s = 0; s < nsrc; ++s) {
        const GemmSource& g = src[s];
        const int64_t row = g.rows ? int64_t(g.rows[i]) : i;
        for (int64_t k = 0; k < g.K; ++k) {
          const float v = g.Xb ? bf16ToFloat(g.Xb[row * g.ldx + k]) : g.X[row * g.ldx + k];
          d[k] = g.relu ? std::max(v, 0.f) : v;
        }
        d += g.K;
      }
    }
    x = xin.data();
    lx = K;
  }
  const int64_t N = L.out();
  if (e.outBf16) {  // into f32 first, then rounded
    yout.resize(size_t(M * N));
    Y = yout.data();
    ldy = N;
  }
  bool acc = e.accumulate && !e.outBf16;
  if (e.addend) {
    for (int64_t i = 0; i < M; ++i) {
      const float* a = e.addend + (e.addRows ? int64_t(e.addRows[i]) : i % e.addPeriod) * e.ldAdd;
      float* y = Y + i * ldy;
      if (acc)
        for (int64_t n = 0; n < N; ++n) y[n] += a[n];
      else
        std::copy(a, a + N, y);
    }
    acc = true;
  }
  libraryGemm(x, M, K, lx, L, r0, Y, ldy, acc, e.bias, e.act);
  if (e.outBf16)
    for (int64_t i = 0; i < M; ++i)
      for (int64_t n = 0; n < N; ++n) e.outBf16[i * e.ldOut + n] = toBf16(Y[i * ldy + n]);
}

void matmul(const RowMat& X, const Dense& L, RowMat& Y, Act act) {
  Y.resize(X.rows(), L.out());
  gemm(X.data(), X.rows(), X.cols(), X.cols(), L, 0, Y.data(), Y.cols(), false,
       L.b.size() ? L.b.data() : nullptr, act);
}

void matmulRows(const RowMat& X, const Dense& L, int64_t r0, RowMat& Y, bool accumulate,
                const float* bias, Act act) {
  if (!accumulate) Y.resize(X.rows(), L.out());
  gemm(X.data(), X.rows(), X.cols(), X.cols(), L, r0, Y.data(), Y.cols(), accumulate, bias, act);
}

}  // namespace hvr::kern
