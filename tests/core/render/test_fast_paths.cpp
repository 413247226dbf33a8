// The batched PairOF on the dispatched GEMMs against the scalar oracle, and mesh-bounded fast
// sampling against reference sampling on the committed (trained) default avatar; the ISA cap
// HVR_ISA_MAX is exercised by a second ctest run of this binary (tests/CMakeLists.txt). The kernels
// alone: tests/kernels/test_kernels.cpp. Why one file of ~1,150 lines: the tests share the
// trained-avatar fixture and the render-and-compare helpers at the top.
#include <gtest/gtest.h>
#include <tbb/task_arena.h>

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <functional>
#include <map>
#include <random>
#include <set>

#include <nlohmann/json.hpp>

#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/geometry/camera.h"
#include "core/geometry/embree_mesh.h"
#include "core/hand/pose.h"
#include "core/image/image_io.h"
#include "core/image/metrics.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"
#include "core/render/proxy_shell.h"
#include "kernels/bf16.h"
#include "kernels/composite.h"
#include "kernels/gemm.h"
#include "kernels/gemm_avx512.h"
#include "kernels/mlp.h"
#include "kernels/pairof.h"

using namespace hvr;

namespace {

const Avatar& defaultAvatar() {
  static const Avatar a = Avatar::load(std::string(HVR_SOURCE_DIR) +
                                       "/assets/avatars/default_right.avatar.safetensors");
  return a;
}

// The README demo pose as a frame input.
FrameInput demoInput() {
  const HandPose pose =
      HandPose::load(std::string(HVR_SOURCE_DIR) + "/assets/poses/demo.pose.json");
  FrameInput in;
  for (int i = 0; i < 45; ++i) in.pose45[i] = pose.hand[size_t(i)];
  in.root = pose.global_orient;
  return in;
}

// Held-out pose k (0..3) of the default avatar: a blend of the prior's key poses k and 7 - k that
// is not a calibration pose itself, with its own root and part-sample seed.
FrameInput heldOutInput(int k) {
  const auto keys = priorKeyPoses();
  FrameInput in;
  in.seed = uint64_t(11 + k);
  const float w = 0.3f + 0.15f * float(k);
  for (int i = 0; i < 45; ++i)
    in.pose45[i] = (1 - w) * keys[size_t(k)][size_t(i)] + w * keys[size_t(7 - k)][size_t(i)];
  in.root = Vec3f(0.2f * float(k) - 0.3f, 0.1f * float(k), 0.05f);
  return in;
}

// Held-out pose k framed automatically at size x size, and its reference-mode frame.
struct HeldOutFrame {
  FrameState fs;
  NeuralRenderParams p;
  NeuralFrame ref;
};
HeldOutFrame heldOutReference(const Avatar& a, int k, int size) {
  HeldOutFrame h{buildFrame(a, heldOutInput(k)), {}, {}};
  autoFrame(h.fs, size, 5.f, &h.p.cam, &h.p.Th);
  h.ref = renderNeural(a, h.fs, h.p);
  return h;
}

// Points around the posed proxy of the default avatar (seed `seed`): every `every`-th vertex pushed
// along its outward normal by each offset (network units).
std::vector<float> pointsAroundProxy(const FrameState& fs, int every,
                                     std::initializer_list<float> offsets) {
  const MatX3f Nv = outwardVertexNormals(fs.posed, fs.sealedFaces);
  std::vector<float> x;
  for (Eigen::Index v = 0; v < fs.posed.rows(); v += every)
    for (float d : offsets)
      for (int c = 0; c < 3; ++c) x.push_back(fs.posed(v, c) + d * Nv(v, c));
  return x;
}

// What bf16 arithmetic predicts for PairOF's error, point by point: the network of
// kern::pairofScalar with the bf16 paths' roundings put back (kernels/pairof.cpp): weights rounded
// to bfloat16 as the paths round them (fc_c folded into lin0 and lin2, and fc_1 beside the
// shortcut, on hvr's fused kernel), and every value a path rounds - the fused kernel's bfloat16
// activations (X0, T0, F0, U, Y, E0-E2), oneDNN's rounded GEMM inputs - given a rounding error.
// Draw 0 rounds to nearest even (an emulation of the path); draws 1.. give each rounding an
// independent error uniform over one bfloat16 ulp of its value (the probabilistic model of
// rounding error: a path's roundings are deterministic, but over thousands of unrelated values
// their errors behave like such draws, so its error at a point is one draw of the model's spread).
// f32 accumulation order and the fused kernel's softplus table (1.2e-6) are left out; both are 2-4
// orders below a bfloat16 ulp.
namespace bf16model {
using kern::RowMat;
using kern::RowVec;
struct Net {
  const kern::PairOFNet& net;
  bool fused;  // hvr's kernel (else oneDNN's bf16 matmuls)
  std::map<const void*, RowMat> cache;
  const RowMat& rounded(const RowMat& W) {
    auto it = cache.find(&W);
    if (it != cache.end()) return it->second;
    RowMat r = W.unaryExpr([](float v) { return kern::bf16ToFloat(kern::toBf16(v)); });
    return cache.emplace(&W, std::move(r)).first->second;
  }
  std::mt19937 rng{12345};
  // Rows 2d, 2d + 1 belong to draw d.
  void round(RowMat& X) {
    std::uniform_real_distribution<float> U(-0.5f, 0.5f);
    for (Eigen::Index r = 0; r < X.rows(); ++r)
      for (Eigen::Index c = 0; c < X.cols(); ++c) {
        float& v = X(r, c);
        if (r < 2) {
          v = kern::bf16ToFloat(kern::toBf16(v));
        } else if (v != 0) {
          int e;
          std::frexp(v, &e);
          v += U(rng) * std::ldexp(1.f, e - 8);
        }
      }
  }
  RowMat rnd(RowMat X) {
    round(X);
    return X;
  }
  // X W (+ b), W as the path holds it
  RowMat mul(const RowMat& X, const RowMat& W, bool bf, const RowVec* b = nullptr) {
    RowMat Y = X * (bf ? rounded(W) : W);
    if (b && b->size()) Y.rowwise() += *b;
    return Y;
  }
  static RowMat relu(RowMat X) { return X.cwiseMax(0.f); }
  static RowMat softplus(RowMat X) {
    return X.unaryExpr([](float v) { return kern::softplus100(v); });
  }
  // max over each draw's two rows, repeated on both
  static RowMat pooled(const RowMat& Y) {
    RowMat P(Y.rows(), Y.cols());
    for (Eigen::Index r = 0; r < Y.rows(); r += 2)
      P.row(r) = P.row(r + 1) = Y.row(r).cwiseMax(Y.row(r + 1));
    return P;
  }
  // The decoder's raw output f for every row of u (rows: [z_k, q_k] of the pair's two bones).
  Eigen::VectorXf f(const RowMat& u) {
    const kern::PointNet& L = net.local;
    const RowMat X0 = mul(u, L.fcPos.Wt, false, &L.fcPos.b);
    const kern::ResBlock& b0 = L.blk[0];
    const Eigen::Index C = b0.fc1.out();
    RowMat Y;
    if (fused) {
      const RowMat A0 = mul(X0, b0.shortcut.Wt, false);
      const RowMat T0 = rnd(relu(mul(relu(rnd(X0)), b0.fc0.Wt, true, &b0.fc0.b)));
      Y = rnd(RowMat(mul(T0, b0.fc1.Wt, true, &b0.fc1.b) + A0));
      for (int k = 1; k < 4; ++k) {
        const kern::ResBlock& b = L.blk[size_t(k)];
        const RowMat P = pooled(Y);
        const RowMat Wf0 = rounded(b.fc0.Wt), Wsc = rounded(b.shortcut.Wt);
        const RowMat T = relu(P) * Wf0.bottomRows(C);
        const RowMat S = P * Wsc.bottomRows(C);
        RowMat U = relu(Y) * Wf0.topRows(C) + T;
        U.rowwise() += b.fc0.b;
        U = rnd(relu(U));
        RowMat Yn = U * rounded(b.fc1.Wt) + Y * Wsc.topRows(C) + S;
        Yn.rowwise() += b.fc1.b;
        Y = rnd(Yn);
      }
      const RowMat z = relu(Y);
      const kern::Dense &c = L.fcC, &l0 = net.dec[0], &l2 = net.dec[2];
      const RowMat Wf0 = c.Wt * l0.Wt;
      const RowVec bf0 = c.b * l0.Wt + l0.b;
      const Eigen::Index h = net.dec[1].out(), fo = c.out();
      const RowMat w2s = l2.Wt * float(1 / std::sqrt(2.0));
      RowMat Wf2(h + c.in(), l2.out());
      Wf2.topRows(h) = w2s.topRows(h);
      Wf2.bottomRows(c.in()) = c.Wt * w2s.bottomRows(fo);
      const RowVec bf2 = l2.b + c.b * w2s.bottomRows(fo);
      RowMat E0 = z * rounded(Wf0);
      E0.rowwise() += bf0;
      E0 = rnd(softplus(E0));
      const RowMat E1 = rnd(softplus(mul(E0, net.dec[1].Wt, true, &net.dec[1].b)));
      RowMat cat(E1.rows(), E1.cols() + z.cols());
      cat << E1, z;
      RowMat E2 = cat * rounded(Wf2);
      E2.rowwise() += bf2;
      E2 = rnd(softplus(E2));
      const RowMat D3 = softplus(mul(E2, net.dec[3].Wt, true, &net.dec[3].b));
      return (D3 * net.dec[4].Wt).col(0).array() + net.dec[4].b[0];
    }
    RowMat T0 = relu(mul(rnd(relu(X0)), b0.fc0.Wt, true, &b0.fc0.b));
    Y = mul(rnd(T0), b0.fc1.Wt, true, &b0.fc1.b) + mul(rnd(X0), b0.shortcut.Wt, true);
    for (int k = 1; k < 4; ++k) {
      const kern::ResBlock& b = L.blk[size_t(k)];
      RowMat cat(Y.rows(), 2 * C);
      cat << Y, pooled(Y);
      const RowMat T = relu(mul(rnd(relu(cat)), b.fc0.Wt, true, &b.fc0.b));
      Y = mul(rnd(T), b.fc1.Wt, true, &b.fc1.b) + mul(rnd(cat), b.shortcut.Wt, true);
    }
    const RowMat feat = mul(rnd(relu(Y)), L.fcC.Wt, true, &L.fcC.b);
    const RowMat d0 = softplus(mul(rnd(feat), net.dec[0].Wt, true, &net.dec[0].b));
    const RowMat d1 = softplus(mul(rnd(d0), net.dec[1].Wt, true, &net.dec[1].b));
    RowMat cat(d1.rows(), d1.cols() + feat.cols());
    cat << d1, feat;
    cat *= float(1 / std::sqrt(2.0));
    const RowMat d2 = softplus(mul(rnd(cat), net.dec[2].Wt, true, &net.dec[2].b));
    const RowMat d3 = softplus(mul(rnd(d2), net.dec[3].Wt, true, &net.dec[3].b));
    return (d3 * net.dec[4].Wt).col(0).array() + net.dec[4].b[0];
  }
  // Occupancy of each draw at x (in: the bones whose box holds x).
  std::vector<float> occupancy(const kern::PairOFFrame& fr, const float* x, uint16_t in,
                               int draws) {
    const Eigen::Vector3f p(x[0], x[1], x[2]);
    float q[kern::kBoneCoords];
    for (int k = 0; k < kern::kBones; ++k) {
      const kern::BoneFrame& b = fr.bones[size_t(k)];
      const Eigen::Vector3f l = b.R.transpose() * (p - b.J);
      for (int j = 0; j < 3; ++j) q[3 * k + j] = l[j];
    }
    const Eigen::Index L = fr.z.cols();
    std::vector<float> val(static_cast<size_t>(draws) * kern::kSlots, 0.f);
    for (int c = 0; c < kern::kPairs; ++c) {
      const int a = net.pairs[size_t(c)][0], b = net.pairs[size_t(c)][1];
      if (!(((in >> a) | (in >> b)) & 1)) continue;
      RowMat u(2 * draws, L + 3);
      for (int d = 0; d < draws; ++d)
        for (int s = 0; s < 2; ++s) {
          const int k = s ? b : a;
          u.row(2 * d + s).head(L) = fr.z.row(k);
          for (int j = 0; j < 3; ++j) u(2 * d + s, L + j) = q[3 * k + j];
        }
      const Eigen::VectorXf fv = f(u);
      for (int d = 0; d < draws; ++d)
        for (int s = 0; s < 2; ++s)
          val[size_t(d) * kern::kSlots + size_t(2 * c + s)] = kern::sigmoid(-fv[2 * d + s]);
    }
    std::vector<float> occ(static_cast<size_t>(draws));
    for (int d = 0; d < draws; ++d) {
      float P[kern::kBones];
      for (int k = 0; k < kern::kBones; ++k) {
        float v[kern::kPairs];
        int n = 0;
        for (int c = 0; c < kern::kPairs; ++c)
          for (int s = 0; s < 2; ++s)
            if (net.pairs[size_t(c)][size_t(s)] == k)
              v[n++] = val[size_t(d) * kern::kSlots + size_t(2 * c + s)];
        P[k] = (in >> k) & 1 ? kern::maskedSoftmax(v, n, net.sigma) : 0.f;
      }
      occ[size_t(d)] = kern::maskedSoftmax(P, kern::kBones, net.sigma);
    }
    return occ;
  }
};
}  // namespace bf16model

}  // namespace
TEST(Gemm, BatchedPairOFOnDispatchedGemmsMatchesScalarOracle) {
  const Avatar& a = defaultAvatar();
  FrameInput in;
  in.seed = 3;
  const FrameState fs = buildFrame(a, in);
  // Points around the surface: every 37th proxy vertex pushed 0..6 mm along its normal either way.
  const std::vector<float> x = pointsAroundProxy(fs, 37, {-0.06f, -0.02f, 0.f, 0.02f, 0.06f});
  const int N = int(x.size() / 3);
  // The scalar oracle once: occupancy, soft occupancies and the bones whose box holds each point.
  std::vector<float> refOcc(static_cast<size_t>(N)), refSoft(static_cast<size_t>(N) * 16);
  std::vector<uint16_t> inBoxes(static_cast<size_t>(N), 0);
  for (int i = 0; i < N; ++i) {
    float part[16];
    kern::pairofScalar(a.pairof, fs.pairof, &x[size_t(3 * i)], &refOcc[size_t(i)],
                       &refSoft[size_t(16 * i)], part);
    for (int k = 0; k < 16; ++k)
      if (part[k] > 0) inBoxes[size_t(i)] = uint16_t(inBoxes[size_t(i)] | (1u << k));
  }
  for (auto [backend, prec] : {std::pair{kern::GemmBackend::Dnnl, kern::Precision::F32},
                               {kern::GemmBackend::Dnnl, kern::Precision::BF16},
                               {kern::GemmBackend::Hvr, kern::Precision::BF16},
                               {kern::GemmBackend::Hvr, kern::Precision::F32}}) {
    std::vector<float> occ(static_cast<size_t>(N)), soft(static_cast<size_t>(N) * 16);
    {
      kern::GemmScope s({backend, prec});
      kern::PairOFScratch scratch;
      for (int b = 0; b < N; b += 1024)
        kern::pairofBatch(a.pairof, fs.pairof, &x[size_t(3 * b)], std::min(1024, N - b),
                          &occ[size_t(b)], &soft[size_t(16 * b)], nullptr, scratch, nullptr);
    }
    double eo = 0, es = 0, mean = 0;
    for (int i = 0; i < N; ++i) {
      const float o = refOcc[size_t(i)];
      eo = std::max(eo, double(std::abs(o - occ[size_t(i)])));
      mean += std::abs(o - occ[size_t(i)]) / N;
      for (int k = 0; k < 16; ++k)
        es = std::max(es, double(std::abs(refSoft[size_t(16 * i + k)] - soft[size_t(16 * i + k)])));
    }
    const bool bf = prec == kern::Precision::BF16 && kern::nativeBf16();
    std::printf("%s: %d points, max |occupancy error| %.3g (mean %.3g), max |soft error| %.3g\n",
                kern::describe({backend, prec}).c_str(), N, eo, mean, es);
    if (!bf) {
      EXPECT_LT(eo, 2e-5);
      EXPECT_LT(es, 2e-5);
      continue;
    }
    // The bf16 paths against what bf16 arithmetic predicts (bf16model above), on every point: the
    // emulation (round to nearest even where the path rounds) must reproduce the path up to its f32
    // accumulation order and softplus table, i.e. within 0.02 anywhere and 1e-4 on average
    // (measured 0.0055-0.0067 / 3.6-6.5e-6 on the 16k-step default avatar, against path errors up
    // to 0.098); and on every 11th point (every offset from the surface), 16 draws of the
    // random-rounding model give each point's expected error: the path's rms error must be within a
    // factor 2 of the model's over the points (measured 1.09-1.36; 0.86-0.87 on every 7th point)
    // and no point beyond 8 of its model rms + 1e-5 (measured 2.7-5.1; a 16-draw estimate of a
    // roughly Gaussian spread). What the errors cost in images: the fast-vs-reference gate below.
    bf16model::Net model{a.pairof, backend == kern::GemmBackend::Hvr, {}};
    constexpr int kDraws = 16;
    double se = 0, sm = 0, emulMean = 0, emulMax = 0, worst = 0;
    int n = 0, beyond = 0;
    for (int i = 0; i < N; ++i) {
      const float o = refOcc[size_t(i)];
      const uint16_t inb = inBoxes[size_t(i)];
      if (!inb) continue;
      const bool drawn = i % 11 == 0;
      const std::vector<float> d =
          model.occupancy(fs.pairof, &x[size_t(3 * i)], inb, drawn ? 1 + kDraws : 1);
      const double diff = std::abs(double(d[0]) - occ[size_t(i)]);
      emulMean += diff / N;
      emulMax = std::max(emulMax, diff);
      if (!drawn) continue;
      double ms = 0;
      for (int k = 1; k <= kDraws; ++k)
        ms += (double(d[size_t(k)]) - o) * (double(d[size_t(k)]) - o) / kDraws;
      const double e = std::abs(double(occ[size_t(i)]) - o);
      se += e * e;
      sm += ms;
      worst = std::max(worst, e / (std::sqrt(ms) + 1e-6));
      beyond += e > 8 * std::sqrt(ms) + 1e-5;
      ++n;
    }
    const double ratio = std::sqrt(se / sm);
    std::printf(
        "  against bf16 arithmetic: the emulation differs by %.3g on average, %.3g at most; over "
        "%d points rms error %.3g, the model's %.3g (ratio %.2f), worst point %.1f model rms\n",
        emulMean, emulMax, n, std::sqrt(se / n), std::sqrt(sm / n), ratio, worst);
    EXPECT_LT(emulMax, 0.02);
    EXPECT_LT(emulMean, 1e-4);
    EXPECT_GT(ratio, 0.5);
    EXPECT_LT(ratio, 2.0);
    EXPECT_EQ(beyond, 0) << "points beyond 8 model rms";
  }
}

// The bone margin (kern::pairofBatch, fast sampling): the batched path with a margin equals the
// scalar oracle with the same margin; a margin that contains every padded box changes no byte; a
// bone outside its tight box grown by the margin contributes nothing, and fewer pairs are
// evaluated.
TEST(PairOF, BoneMarginSkipsOnlyBonesFarFromTheirPart) {
  const Avatar& a = defaultAvatar();
  FrameInput in;
  in.seed = 5;
  const FrameState fs = buildFrame(a, in);
  const std::vector<float> x = pointsAroundProxy(fs, 23, {-0.04f, 0.f, 0.03f, 0.1f, 0.2f});
  const int N = int(x.size() / 3);
  auto batch = [&](float margin, kern::PairOFStats* st) {
    std::vector<float> out(size_t(N) * 17);
    kern::GemmScope g({kern::GemmBackend::Eigen, kern::Precision::F32});
    kern::PairOFScratch scratch;
    for (int b = 0; b < N; b += 512) {
      const int m = std::min(512, N - b);
      std::vector<float> soft(size_t(m) * 16);
      kern::pairofBatch(a.pairof, fs.pairof, &x[size_t(3 * b)], m, &out[size_t(b)], soft.data(),
                        nullptr, scratch, st, margin);
      std::copy(soft.begin(), soft.end(), out.begin() + N + 16 * b);
    }
    return out;
  };
  kern::PairOFStats full, wide, cut;
  const std::vector<float> none = batch(0.f, &full), huge = batch(100.f, &wide),
                           m25 = batch(0.25f, &cut);
  EXPECT_EQ(none, huge) << "a margin beyond every padded box is the reference's test";
  EXPECT_EQ(full.pairEvals, wide.pairEvals);
  EXPECT_LT(cut.pairEvals, full.pairEvals * 9 / 10) << "25 mm must skip pairs on these points";
  double err = 0;
  int skippedBones = 0;
  for (int i = 0; i < N; ++i) {
    float o, so[16];
    kern::pairofScalar(a.pairof, fs.pairof, &x[size_t(3 * i)], &o, so, nullptr, 0.25f);
    err = std::max(err, double(std::abs(o - m25[size_t(i)])));
    for (int k = 0; k < 16; ++k) {
      err = std::max(err, double(std::abs(so[k] - m25[size_t(N + 16 * i + k)])));
      // Outside the tight box + margin (but inside the padded one) a bone's soft occupancy is 0.
      const kern::BoneFrame& b = fs.pairof.bones[size_t(k)];
      const Eigen::Vector3f l =
          b.R.transpose() *
          (Eigen::Vector3f(x[size_t(3 * i)], x[size_t(3 * i + 1)], x[size_t(3 * i + 2)]) - b.J);
      const Eigen::Vector3f d = (l - b.c).cwiseAbs(), nearHalf = b.half / a.cfg.bboxPadding +
                                                                 Eigen::Vector3f::Constant(0.25f);
      const bool padded = (d.array() < b.half.array()).all(),
                 nearPart = (d.array() < nearHalf.array()).all();
      if (padded && !nearPart) {
        ++skippedBones;
        EXPECT_EQ(m25[size_t(N + 16 * i + k)], 0.f) << "point " << i << " bone " << k;
      }
    }
  }
  std::printf(
      "%d points: pair evaluations %lld -> %lld with a 25 mm bone margin (%d skipped bone slots); "
      "batched vs scalar %.3g\n",
      N, (long long)full.pairEvals, (long long)cut.pairEvals, skippedBones, err);
  EXPECT_GT(skippedBones, 0);
  EXPECT_LT(err, 2e-5);
}

// The committed default avatar's calibrated bone margin, judged on held-out poses at 128x128 (the
// live size): against the same frames without it, no frame below 55 dB loses more than 1.5 dB in
// rgb or alpha (hvr calibrate allows 1 dB at 64x64), every frame stays at 40 dB, and PairOF
// evaluates fewer pairs.
TEST(FastSampling, CalibratedBoneMarginCostsLittleOnHeldOutPoses) {
  const Avatar& a = defaultAvatar();
  ASSERT_GT(a.cfg.shell.boneMargin, 0.f)
      << "the committed default avatar is calibrated with a bone margin";
  int64_t with = 0, without = 0;
  for (int k = 0; k < 3; ++k) {
    auto [fs, p, ref] = heldOutReference(a, k, 128);
    p.sampling = Sampling::Fast;
    p.fastBoneMargin = 0;
    const NeuralFrame off = renderNeural(a, fs, p);
    p.fastBoneMargin = -1;
    const NeuralFrame on = renderNeural(a, fs, p);
    const double lossRgb = psnr(off.rgb, ref.rgb) - psnr(on.rgb, ref.rgb),
                 lossAlpha = psnr(off.alpha, ref.alpha) - psnr(on.alpha, ref.alpha);
    std::printf(
        "held-out pose %d: bone margin %.0f mm costs rgb %.2f dB, alpha %.2f dB (now %.2f / %.2f "
        "dB against reference); pairs %lld -> %lld\n",
        k, 100 * a.cfg.shell.boneMargin, lossRgb, lossAlpha, psnr(on.rgb, ref.rgb),
        psnr(on.alpha, ref.alpha), (long long)off.stats.pairEvals, (long long)on.stats.pairEvals);
    // A loss counts while the frame is below 55 dB against reference (above, its rms error is
    // under 0.002: the 16k-step PairOF on the AVX2 path lost 1.68 dB alpha at 64.6 dB).
    if (psnr(on.rgb, ref.rgb) < 55.0) {
      EXPECT_LE(lossRgb, 1.5) << "pose " << k;
    }
    if (psnr(on.alpha, ref.alpha) < 55.0) {
      EXPECT_LE(lossAlpha, 1.5) << "pose " << k;
    }
    EXPECT_GE(psnr(on.alpha, ref.alpha), 40.0);
    EXPECT_GE(psnr(on.rgb, ref.rgb), 40.0);
    with += on.stats.pairEvals;
    without += off.stats.pairEvals;
  }
  EXPECT_LT(with, without * 95 / 100);
}

TEST(FastSampling, CalibratedShellMatchesReferenceOnTheDefaultAvatar) {
  const Avatar& a = defaultAvatar();
  ASSERT_TRUE(a.cfg.shell.valid) << "the committed default avatar carries hvr calibrate's margins";
  // Held-out poses: blends of the prior's key poses that are not the calibration poses themselves.
  double worstRgb = 1e9, worstAlpha = 1e9;
  int64_t fastSamples = 0, refSamples = 0;
  for (int k = 0; k < 4; ++k) {
    auto [fs, p, ref] = heldOutReference(a, k, 64);
    // A fast render in bf16 runs on a frame state built in bf16 too (what frameStateFor gives it).
    FrameInput in = fs.input;
    in.precision = resolveGemm(a, Sampling::Fast, PrecisionRequest::Auto).precision;
    const FrameState fsAuto = buildFrame(a, in);
    for (PrecisionRequest pr : {PrecisionRequest::F32, PrecisionRequest::Auto}) {
      p.sampling = Sampling::Fast;
      p.precision = pr;
      const FrameState& st = pr == PrecisionRequest::Auto ? fsAuto : fs;
      const NeuralFrame fast = renderNeural(a, st, p);
      const double pr_ = psnr(fast.rgb, ref.rgb), pa = psnr(fast.alpha, ref.alpha);
      std::printf(
          "pose %d (%s, frame state %s): fast vs reference rgb %.2f dB, alpha %.2f dB; samples "
          "%lld vs %lld\n",
          k, fast.stats.gemm.c_str(), fast.image.attributes.at("frame_precision").c_str(), pr_, pa,
          (long long)fast.stats.samples, (long long)ref.stats.samples);
      {  // where the alpha differs most (a failing frame is often one pixel)
        const int W = fast.image.width, H = fast.image.height;
        size_t w = 0;
        for (size_t i = 0; i < fast.alpha.size(); ++i)
          if (std::abs(fast.alpha[i] - ref.alpha[i]) > std::abs(fast.alpha[w] - ref.alpha[w]))
            w = i;
        const int x = int(w % size_t(W)), y = int(w / size_t(W));
        auto refAt = [&](int u, int v) {  // 0 outside the frame
          return u < 0 || v < 0 || u >= W || v >= H ? 0.f : ref.alpha[size_t(v * W + u)];
        };
        std::printf(
            "  worst alpha pixel (%d, %d): fast %.3f, reference %.3f (its 4 neighbours: %.2f %.2f "
            "%.2f %.2f)\n",
            x, y, fast.alpha[w], ref.alpha[w], refAt(x - 1, y), refAt(x + 1, y), refAt(x, y - 1),
            refAt(x, y + 1));
      }
      worstRgb = std::min(worstRgb, pr_);
      worstAlpha = std::min(worstAlpha, pa);
      fastSamples += fast.stats.samples;
      refSamples += ref.stats.samples;
      EXPECT_GE(pr_, 40.0) << "pose " << k;
      EXPECT_GE(pa, 40.0) << "pose " << k;
      // Same request, same precision and ISA: same bytes.
      const NeuralFrame again = renderNeural(a, st, p);
      EXPECT_EQ(encodeExr(again.image, ExrCompression::Zip),
                encodeExr(fast.image, ExrCompression::Zip));
    }
  }
  std::printf(
      "worst frame: rgb %.2f dB, alpha %.2f dB; fast evaluates %.1f %% of the reference samples\n",
      worstRgb, worstAlpha, 100.0 * double(fastSamples) / double(refSamples));
  EXPECT_LT(fastSamples, refSamples / 4) << "the shell must save most of the samples";
}

// The coarse phase (every coarseStride-th grid sample until the field shows) never steps over a
// finger: a ray through a chord thinner than the stride gets a sample within one grid spacing of
// the proxy + 1 mm (kCoarseGuard). Against the same frames with coarse-then-refine off, on the demo
// pose and four held-out poses at 64x64 and 128x128, no pixel's alpha moves by more than 0.02. On
// the 16k-step default avatar without the guard a silhouette pixel went from alpha 1 to 0 and
// fringe pixels lost up to 0.12; with the bare proxy as the guard 0.12; with 1 mm 3e-4.
TEST(FastSampling, CoarsePhaseNeverStepsOverAFinger) {
  const Avatar& a = defaultAvatar();
  double worst = 0;
  int64_t coarseSamples = 0, denseSamples = 0;
  for (int size : {64, 128})
    for (int pose = 0; pose < 5; ++pose) {
      const FrameState fs = buildFrame(a, pose == 0 ? demoInput() : heldOutInput(pose - 1));
      NeuralRenderParams p;
      p.sampling = Sampling::Fast;
      p.precision = PrecisionRequest::F32;
      p.fastPixelTolerance = 0;  // every ray marched
      autoFrame(fs, size, 5.f, &p.cam, &p.Th);
      ASSERT_GT(p.coarseStride, 1) << "coarse-then-refine is on by default";
      const NeuralFrame coarse = renderNeural(a, fs, p);
      p.coarseStride = 1;
      const NeuralFrame dense = renderNeural(a, fs, p);
      size_t w = 0;
      for (size_t i = 0; i < coarse.alpha.size(); ++i)
        if (std::abs(coarse.alpha[i] - dense.alpha[i]) > std::abs(coarse.alpha[w] - dense.alpha[w]))
          w = i;
      const double d = std::abs(coarse.alpha[w] - dense.alpha[w]);
      std::printf(
          "%dx%d pose %d: worst alpha change %.4f at (%d, %d) %.3f %.3f; samples %lld vs %lld "
          "dense\n",
          size, size, pose, d, int(w % size_t(size)), int(w / size_t(size)), coarse.alpha[w],
          dense.alpha[w], (long long)coarse.stats.samples, (long long)dense.stats.samples);
      EXPECT_LE(d, 0.02) << size << "x" << size << " pose " << pose;
      worst = std::max(worst, d);
      coarseSamples += coarse.stats.samples;
      denseSamples += dense.stats.samples;
    }
  std::printf("worst %.4f; coarse-then-refine evaluates %.1f %% of the dense samples\n", worst,
              100.0 * double(coarseSamples) / double(denseSamples));
  EXPECT_LT(coarseSamples, denseSamples) << "the coarse phase still saves samples";
}

// Image-space interpolation (NeuralRenderParams::fastPixelTolerance): every pixel it fills is
// exactly the mean of its 2 or 4 neighbours one lattice step away (steps 4, 2, 1 by the pixel's
// coordinates), all of them foreground; the filled pixels stay close to their own marched rays; and
// tolerance 0 marches every ray, byte for byte the frame without it.
TEST(FastSampling, ImageSpaceInterpolationIsTheMeanOfItsNeighbours) {
  const Avatar& a = defaultAvatar();
  ASSERT_GT(a.cfg.shell.pixelTolerance, 0.f)
      << "the committed default avatar is calibrated with a pixel tolerance";
  const FrameState fs = buildFrame(a, demoInput());
  NeuralRenderParams p;
  p.sampling = Sampling::Fast;
  autoFrame(fs, 128, 5.f, &p.cam, &p.Th);
  const NeuralFrame fr = renderNeural(a, fs, p);
  p.fastPixelTolerance = 0;
  const NeuralFrame marched = renderNeural(a, fs, p);
  ASSERT_EQ(fr.interpolated.size(), fr.alpha.size());
  EXPECT_TRUE(marched.interpolated.empty());
  const int W = p.cam.width, H = p.cam.height;
  int64_t n = 0, nBackground = 0;
  double maxErr = 0;
  for (int v = 0; v < H; ++v)
    for (int u = 0; u < W; ++u) {
      const size_t px = size_t(v) * size_t(W) + size_t(u);
      if (fr.interpolated[px] != 1) continue;
      ++n;
      int h = 4;
      while (h > 1 && ((u | v) & (h - 1))) h >>= 1;
      ASSERT_LT(h, 4) << "lattice pixels are always marched";
      std::vector<size_t> nb;
      const bool ou = (u / h) & 1, ov = (v / h) & 1;
      if (ou && ov)
        nb = {size_t((v - h) * W + u - h), size_t((v - h) * W + u + h), size_t((v + h) * W + u - h),
              size_t((v + h) * W + u + h)};
      else if (ou)
        nb = {size_t(v * W + u - h), size_t(v * W + u + h)};
      else
        nb = {size_t((v - h) * W + u), size_t((v + h) * W + u)};
      float alpha = 0, rgb[3] = {};
      int fg = 0;
      for (size_t q : nb) fg += fr.alpha[q] > p.fastPixelBackground;
      if (fg == 0) {
        // Background from background neighbours: what its own ray gives is (almost) nothing too.
        ++nBackground;
        EXPECT_LE(marched.alpha[px], 0.02f) << u << "," << v;
      } else {
        for (size_t q : nb)
          EXPECT_GT(fr.alpha[q], 0.f) << "neighbours are all foreground or all background";
      }
      for (size_t q : nb) {
        alpha += fr.alpha[q] / float(nb.size());
        for (int c = 0; c < 3; ++c) rgb[c] += fr.rgb[3 * q + size_t(c)] / float(nb.size());
      }
      EXPECT_NEAR(fr.alpha[px], alpha, 1e-6f) << u << "," << v;
      for (int c = 0; c < 3; ++c) {
        EXPECT_NEAR(fr.rgb[3 * px + size_t(c)], rgb[c], 1e-6f) << u << "," << v;
        maxErr = std::max(
            maxErr, double(std::abs(fr.rgb[3 * px + size_t(c)] - marched.rgb[3 * px + size_t(c)])));
      }
    }
  const double prgb = psnr(fr.rgb, marched.rgb), pa = psnr(fr.alpha, marched.alpha);
  std::printf(
      "%lld of %lld rays interpolated (%lld as background; tolerance %g), %lld vs %lld samples; "
      "against marching them: rgb %.2f dB, alpha %.2f dB, "
      "worst pixel %.3f\n",
      (long long)n, (long long)fr.stats.validRays, (long long)nBackground,
      a.cfg.shell.pixelTolerance, (long long)fr.stats.samples, (long long)marched.stats.samples,
      prgb, pa, maxErr);
  EXPECT_EQ(n, fr.stats.interpolatedPixels);
  EXPECT_GT(nBackground, n / 10) << "the fringe around the hand interpolates as background";
  EXPECT_GT(n, fr.stats.validRays / 5) << "the demo hand's interior interpolates";
  EXPECT_LT(fr.stats.samples, marched.stats.samples * 0.85);
  EXPECT_GE(prgb, 45.0);
  EXPECT_GE(pa, 45.0);
  EXPECT_LT(maxErr, 0.15)
      << "the tolerance bounds the neighbours' spread, so the mean stays near the pixel's own ray";
  p.fastPixelTolerance = 0;
  NeuralRenderParams q = p;
  q.fastPixelLevels = 0;
  EXPECT_EQ(encodeExr(renderNeural(a, fs, q).image, ExrCompression::Zip),
            encodeExr(marched.image, ExrCompression::Zip));
}

// Shading at the neighbours' geometry (NeuralRenderParams::fastPixelShade), judged on the trained
// default avatar (the demo pose and four held-out blends of the prior's key poses, at 64x64 and
// 128x128) against marching those pixels' rays: their alpha stays within 0.075, 3/4 of the pixel
// tolerance their neighbours' alphas may spread by (measured at most 0.052, AVX2 and AVX-512; the
// offset test keeps folds out, the region test the gaps between touching fingers: 0.67 without
// it), their colour within 0.2 and 0.02 rms (one SELF point for the ray's few shaded samples:
// measured 0.011-0.015 rms, albedo and illumination about equally), the frame within 4.5 dB of
// interpolation alone (measured 1.6-4.1 dB) and at least 46 dB rgb / 49 dB alpha against
// marching every ray (measured 47.0-50.8 / 56.9-62.3 on the 10k-step PairOF; 46.3-50.1 /
// 58.8-73.8 on the 16k-step one, whose sharper hand interpolates a little worse), with fewer
// samples. At pixel tolerance 0.1,
// where these bounds were measured: a smaller tolerance (the avatar's calibrated one) sends more
// pixels this way instead of interpolating them, better against reference: the calibration's gate.
TEST(FastSampling, GeometryShadedPixelsStayNearTheirOwnRays) {
  const Avatar& a = defaultAvatar();
  int64_t shaded = 0, samples = 0, samplesOff = 0;
  for (int size : {64, 128})
    for (int pose = 0; pose < 5; ++pose) {
      const FrameState fs = buildFrame(a, pose == 0 ? demoInput() : heldOutInput(pose - 1));
      NeuralRenderParams p;
      p.sampling = Sampling::Fast;
      p.fastPixelTolerance = 0.1f;
      autoFrame(fs, size, 5.f, &p.cam, &p.Th);
      ASSERT_TRUE(p.fastPixelShade) << "on by default";
      const NeuralFrame fr = renderNeural(a, fs, p);
      NeuralRenderParams q = p;
      q.fastPixelShade = false;
      const NeuralFrame off = renderNeural(a, fs, q);
      q.fastPixelTolerance = 0;
      const NeuralFrame marched = renderNeural(a, fs, q);
      double e2 = 0, emax = 0, eamax = 0;
      int64_t n = 0;
      for (size_t px = 0; px < fr.alpha.size(); ++px) {
        if (fr.interpolated[px] != 2) continue;
        ++n;
        for (int c = 0; c < 3; ++c) {
          const double d = fr.rgb[3 * px + size_t(c)] - marched.rgb[3 * px + size_t(c)];
          e2 += d * d;
          emax = std::max(emax, std::abs(d));
        }
        eamax = std::max(eamax, double(std::abs(fr.alpha[px] - marched.alpha[px])));
      }
      const double rms = std::sqrt(e2 / double(std::max<int64_t>(1, 3 * n)));
      const double prgb = psnr(fr.rgb, marched.rgb), pa = psnr(fr.alpha, marched.alpha),
                   prgbOff = psnr(off.rgb, marched.rgb);
      std::printf(
          "%dx%d pose %d: %lld pixels shaded at their neighbours' geometry, against their own rays "
          "rms rgb %.4f (max %.4f), max alpha %.4f; "
          "frame against marching every ray: rgb %.2f dB (interpolation alone %.2f), alpha %.2f "
          "dB; samples %lld (interpolation alone %lld, marched %lld)\n",
          size, size, pose, (long long)n, rms, emax, eamax, prgb, prgbOff, pa,
          (long long)fr.stats.samples, (long long)off.stats.samples,
          (long long)marched.stats.samples);
      EXPECT_EQ(n, fr.stats.geometryShadedPixels);
      EXPECT_LT(eamax, 0.75 * p.fastPixelTolerance);
      EXPECT_LT(emax, 0.2);
      EXPECT_LT(rms, 0.02);
      EXPECT_GE(prgb, 46.0);
      EXPECT_GE(prgb, prgbOff - 4.5);
      EXPECT_GE(pa, 49.0);
      EXPECT_EQ(off.stats.geometryShadedPixels, 0);
      shaded += n;
      samples += fr.stats.samples;
      samplesOff += off.stats.samples;
    }
  EXPECT_GT(shaded, 2000) << "textured interiors are shaded at their neighbours' geometry";
  EXPECT_LT(samples, samplesOff * 0.92);
}

// Shade merging moves only colour weight: alpha is the same bits, a pixel's colour moves by at most
// the merge budget (colours are in [0, 1]) and far less on average, and SELF runs on fewer samples.
TEST(FastSampling, ShadeMergingMovesOnlySmallWeights) {
  const Avatar& a = defaultAvatar();
  const FrameState fs = buildFrame(a, demoInput());
  NeuralRenderParams p;
  p.sampling = Sampling::Fast;
  p.fastPixelTolerance = 0;  // the same rays marched either way
  autoFrame(fs, 96, 5.f, &p.cam, &p.Th);
  ASSERT_GT(p.fastShadeMerge, 0.f);
  const NeuralFrame merged = renderNeural(a, fs, p);
  NeuralRenderParams q = p;
  q.fastShadeMerge = 0;
  const NeuralFrame full = renderNeural(a, fs, q);
  EXPECT_EQ(merged.alpha, full.alpha);
  double worst = 0;
  for (size_t i = 0; i < full.rgb.size(); ++i)
    worst = std::max(worst, double(std::abs(merged.rgb[i] - full.rgb[i])));
  const double prgb = psnr(merged.rgb, full.rgb);
  std::printf(
      "shade merging: %lld -> %lld shaded samples, rgb %.2f dB against shading every sample, worst "
      "%.4f\n",
      (long long)full.stats.shaded, (long long)merged.stats.shaded, prgb, worst);
  EXPECT_LE(worst, p.fastShadeMergeBudget);
  EXPECT_GE(prgb, 50.0);
  EXPECT_LT(merged.stats.shaded, full.stats.shaded * 0.9);
}

// Every neural frame's header records what ran in the formats a request takes (local renders, the
// server and batch jobs alike): the pose, the camera (fed back as --camera it is the same camera),
// the edit (fed back as an appearance it is the same edit), the avatar and the seed.
// `--precision auto` follows the avatar's calibration (ShellMargins::fastBf16, measured by hvr
// calibrate against the 40 dB fast-vs-reference gate): bf16 where the CPU has it unless the
// avatar's bf16 failed the gate; explicit bf16 is still honoured, reference sampling stays f32; the
// flag survives a save and load, and the frame's header says what ran.
TEST(Precision, AutoFollowsTheAvatarsBf16Calibration) {
  Avatar a = defaultAvatar();
  ASSERT_EQ(a.cfg.shell.fastBf16, 1) << "the default avatar was calibrated on a bf16 CPU: it holds";
  const kern::Precision native = kern::nativeBf16() ? kern::Precision::BF16 : kern::Precision::F32;
  EXPECT_EQ(resolveGemm(a, Sampling::Fast, PrecisionRequest::Auto).precision, native);
  EXPECT_EQ(resolveGemm(a, Sampling::Reference, PrecisionRequest::Auto).precision,
            kern::Precision::F32);
  ShellMargins m = a.cfg.shell;
  m.fastBf16 = 0;
  a.setShell(m);
  EXPECT_EQ(resolveGemm(a, Sampling::Fast, PrecisionRequest::Auto).precision, kern::Precision::F32);
  EXPECT_EQ(resolveGemm(a, Sampling::Fast, PrecisionRequest::BF16).precision, native);
  const std::string dir = testing::TempDir() + "/hvr_precision_flag";
  std::filesystem::create_directories(dir);
  a.save(dir + "/failing.avatar.safetensors");
  Avatar b = Avatar::load(dir + "/failing.avatar.safetensors");
  EXPECT_EQ(b.cfg.shell.fastBf16, 0);
  const FrameState fs = buildFrame(b, FrameInput{});
  NeuralRenderParams p;
  p.sampling = Sampling::Fast;
  autoFrame(fs, 16, 5.f, &p.cam, &p.Th);
  const NeuralFrame fr = renderNeural(b, fs, p);
  EXPECT_NE(fr.stats.gemm.find("f32"), std::string::npos) << fr.stats.gemm;
  m.fastBf16 = -1;  // not measured (calibrated without native bf16): bf16 where the CPU has it
  a.setShell(m);
  EXPECT_EQ(resolveGemm(a, Sampling::Fast, PrecisionRequest::Auto).precision, native);
  std::filesystem::remove_all(dir);
}

TEST(FastSampling, FrameHeaderRecordsWhatRan) {
  const Avatar& a = defaultAvatar();
  FrameInput in;
  in.seed = 9;
  in.pose45 = Eigen::Map<const Eigen::Matrix<float, 45, 1>>(priorKeyPoses()[3].data());
  in.root = Vec3f(0.1f, -0.2f, 0.3f);
  const FrameState fs = buildFrame(a, in);
  NeuralRenderParams p;
  p.sampling = Sampling::Fast;
  autoFrame(fs, 32, 5.f, &p.cam, &p.Th);
  p.cam.T = Vec3f(0.2f, -0.1f, 0.5f);  // a camera that is not the identity
  p.edit.lightScale = 1.5f;
  p.edit.shadowMask = (1u << 13) | (1u << 14);
  p.edit.albedoShift = Vec3f(0.1f, 0, -0.05f);
  const NeuralFrame fr = renderNeural(a, fs, p);
  const auto& at = fr.image.attributes;
  EXPECT_EQ(at.at("avatar"), "default_right");
  EXPECT_EQ(at.at("seed"), "9");
  const HandPose pose = HandPose::fromJson(at.at("pose"), "hvr/pose");
  for (int i = 0; i < 45; ++i) EXPECT_EQ(pose.hand[size_t(i)], in.pose45[i]);
  EXPECT_EQ(pose.global_orient, in.root);
  EXPECT_NEAR((pose.transl - p.Th / a.cfg.scale).norm(), 0, 1e-7);
  const Camera cam = Camera::fromJson(at.at("camera"), "hvr/camera");
  EXPECT_EQ(cam.width, 32);
  EXPECT_FLOAT_EQ(cam.fx, p.cam.K(0, 0));
  EXPECT_FLOAT_EQ(cam.cy, p.cam.K(1, 2));
  EXPECT_NEAR((cam.t - p.cam.T / a.cfg.scale).norm(), 0, 1e-7) << "metres";
  EXPECT_NEAR((cam.R - p.cam.R).norm(), 0, 1e-7);
  const auto edit = nlohmann::json::parse(at.at("edit"));
  EXPECT_EQ(edit.at("shadow_bones"), (std::vector<int>{13, 14}));
  EXPECT_FLOAT_EQ(edit.at("light_scale").get<float>(), 1.5f);
  EXPECT_FLOAT_EQ(edit.at("albedo_shift")[2].get<float>(), -0.05f);
  EXPECT_NE(at.at("sampling").find("fast"), std::string::npos);
  EXPECT_FALSE(at.at("gemm").empty());
}

// A left hand from the right avatar (issue 14): the pose mirrored (axis-angles (x, y, z) -> (x, -y,
// -z)), rendered in the mirrored world and flipped back. So the left hand whose mirror image is
// pose P, seen by the mirror of camera C, is exactly the right hand in P seen by C, flipped
// left-right - every layer, the normals' x negated - and its header names the left pose and the
// requested camera. A non-square image with an off-centre principal point and a turned camera
// catches a wrong flip axis or cx.
TEST(FastSampling, LeftHandIsTheMirrorImageOfTheRightHand) {
  const Avatar& a = defaultAvatar();
  ASSERT_EQ(a.cfg.side, Side::Right);
  FrameInput right;
  right.seed = 4;
  right.pose45 = Eigen::Map<const Eigen::Matrix<float, 45, 1>>(priorKeyPoses()[5].data());
  right.root = Vec3f(0.3f, 1.2f, -0.2f);
  const FrameInput left = mirrorInput(right);
  EXPECT_EQ(mirrorInput(left).pose45, right.pose45) << "an involution";
  EXPECT_FLOAT_EQ(left.pose45[4], -right.pose45[4]);
  EXPECT_FLOAT_EQ(left.pose45[3], right.pose45[3]);
  const FrameState fs = buildFrame(a, right);
  NeuralRenderParams C;
  C.sampling = Sampling::Fast;
  autoFrame(fs, 40, 5.f, &C.cam, &C.Th);
  C.cam.width = 40;
  C.cam.height = 32;
  C.cam.K(0, 2) -= 3.5f;
  C.cam.R = Eigen::AngleAxisf(0.2f, Vec3f(0.3f, 1.f, 0.1f).normalized()).toRotationMatrix();
  C.cam.T = Vec3f(0.4f, -0.2f, 0.6f);
  const NeuralRenderParams Q = mirrorParams(C);  // the camera the left request asks for
  EXPECT_NEAR((mirrorParams(Q).cam.R - C.cam.R).norm(), 0, 1e-7);
  EXPECT_FLOAT_EQ(Q.cam.K(0, 2), 39.f - C.cam.K(0, 2));
  const NeuralFrame r = renderNeural(a, fs, C);
  // The left request as the renderers run it: the mirrored input's frame state is `fs`.
  NeuralFrame l = renderNeural(a, buildFrame(a, mirrorInput(left)), mirrorParams(Q));
  mirrorFrame(&l, Q, left, Side::Left, a.cfg.scale);
  const int W = 40, H = 32;
  int64_t fg = 0;
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const size_t i = size_t(y * W + x), m = size_t(y * W + (W - 1 - x));
      ASSERT_EQ(l.alpha[i], r.alpha[m]) << x << "," << y;
      for (int c = 0; c < 3; ++c) ASSERT_EQ(l.rgb[3 * i + size_t(c)], r.rgb[3 * m + size_t(c)]);
      fg += r.alpha[m] > 0.5f;
    }
  EXPECT_GT(fg, 50) << "the hand is in view";
  for (const char* ch : {"Z", "N.X", "N.Y", "illum.Y", "albedo.G"}) {
    const Channel* cl = l.image.find(ch);
    const Channel* cr = r.image.find(ch);
    ASSERT_TRUE(cl && cr) << ch;
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        const float want =
            (std::string(ch) == "N.X" ? -1.f : 1.f) * cr->data[size_t(y * W + (W - 1 - x))];
        const float got = cl->data[size_t(y * W + x)];
        ASSERT_TRUE(got == want || (std::isinf(got) && std::isinf(want)))
            << ch << " at " << x << "," << y;
      }
  }
  const auto& at = l.image.attributes;
  const HandPose pose = HandPose::fromJson(at.at("pose"), "hvr/pose");
  EXPECT_EQ(pose.side, Side::Left);
  for (int i = 0; i < 45; ++i) EXPECT_EQ(pose.hand[size_t(i)], left.pose45[i]);
  const Camera cam = Camera::fromJson(at.at("camera"), "hvr/camera");
  EXPECT_FLOAT_EQ(cam.cx, Q.cam.K(0, 2));
  EXPECT_NEAR((cam.R - Q.cam.R).norm(), 0, 1e-6);
  EXPECT_NEAR((cam.t - Q.cam.T / a.cfg.scale).norm(), 0, 1e-6);
}

// A pose's Embree scenes (the shell and the sealed proxy) are built by its first render and reused
// by the next camera; the reused scenes give the bytes a fresh build gives.
TEST(FastSampling, SceneReuseAcrossCamerasIsExact) {
  const Avatar& a = defaultAvatar();
  ASSERT_TRUE(a.cfg.shell.valid);
  FrameInput in;
  in.seed = 5;
  in.pose45 = Eigen::Map<const Eigen::Matrix<float, 45, 1>>(priorKeyPoses()[2].data());
  const FrameState fs = buildFrame(a, in);
  NeuralRenderParams p;
  p.sampling = Sampling::Fast;
  autoFrame(fs, 48, 5.f, &p.cam, &p.Th);
  renderNeural(a, fs, p);
  const auto shell = fs.scenes->shell;
  const auto sealed = fs.scenes->sealed;
  ASSERT_TRUE(shell && sealed) << "the first render builds both scenes";
  // a second camera: shifted sideways and back, wider, another principal point
  NeuralRenderParams q = p;
  q.cam.T = p.cam.T + Vec3f(0.1f, -0.05f, 0.3f);
  q.cam.K(0, 2) += 3.f;
  q.cam.K(0, 0) *= 0.5f;  // wider: background around the hand
  q.cam.K(1, 1) *= 0.5f;
  const NeuralFrame reused = renderNeural(a, fs, q);
  EXPECT_EQ(fs.scenes->shell, shell) << "the second camera reuses the shell";
  EXPECT_EQ(fs.scenes->sealed, sealed);
  const FrameState fresh = buildFrame(a, in);
  const NeuralFrame built = renderNeural(a, fresh, q);
  EXPECT_GT(built.stats.shaded, 0);
  // Background depth is +infinity (OpenEXR's convention), foreground finite.
  const Channel* Z = built.image.find("Z");
  ASSERT_NE(Z, nullptr);
  size_t bg = 0;
  for (size_t i = 0; i < built.alpha.size(); ++i) {
    if (built.alpha[i] == 0.f) {
      EXPECT_TRUE(std::isinf(Z->data[i])) << i;
      ++bg;
    } else {
      EXPECT_TRUE(std::isfinite(Z->data[i])) << i;
    }
  }
  EXPECT_GT(bg, 0u);
  EXPECT_EQ(encodeExr(reused.image, ExrCompression::Zip),
            encodeExr(built.image, ExrCompression::Zip));
}

// A pose's scenes are refitted from the avatar's pool (every tree built once over the rest-pose
// proxy): what a frame traces depends on its pose only, not on which pose a pooled scene served
// before.
TEST(FastSampling, RefittedScenesDependOnThePoseOnly) {
  Avatar a = defaultAvatar();
  a.proxyScenes = newProxySceneSlot();  // a pool of its own
  FrameInput x, y;
  x.seed = y.seed = 3;
  x.pose45 = Eigen::Map<const Eigen::Matrix<float, 45, 1>>(priorKeyPoses()[1].data());
  y.pose45 = Eigen::Map<const Eigen::Matrix<float, 45, 1>>(priorKeyPoses()[2].data());  // a fist
  NeuralRenderParams p;
  p.sampling = Sampling::Fast;
  std::vector<uint8_t> first;
  std::set<const EmbreeMesh*> pooled;
  {
    const FrameState fx = buildFrame(a, x);
    autoFrame(fx, 48, 5.f, &p.cam, &p.Th);
    first = encodeExr(renderNeural(a, fx, p).image, ExrCompression::Zip);
    ASSERT_TRUE(fx.scenes->sealed && fx.scenes->shell && fx.scenes->guard);
    pooled = {fx.scenes->sealed.get(), &fx.scenes->shell->mesh(), &fx.scenes->guard->mesh()};
  }
  {
    const FrameState fy = buildFrame(a, y);
    NeuralRenderParams q = p;
    autoFrame(fy, 48, 5.f, &q.cam, &q.Th);
    renderNeural(a, fy, q);
    EXPECT_TRUE(pooled.count(fy.scenes->sealed.get()) && pooled.count(&fy.scenes->shell->mesh()) &&
                pooled.count(&fy.scenes->guard->mesh()))
        << "the fist refits the released scenes";
  }
  const FrameState fx2 = buildFrame(a, x);
  const NeuralFrame again = renderNeural(a, fx2, p);
  EXPECT_TRUE(pooled.count(fx2.scenes->sealed.get()) && pooled.count(&fx2.scenes->shell->mesh()) &&
              pooled.count(&fx2.scenes->guard->mesh()));
  EXPECT_EQ(encodeExr(again.image, ExrCompression::Zip), first);
  // Without a pool every scene is built over its own pose: another tree, the same crossings but at
  // exactly shared edges.
  Avatar b = a;
  b.proxyScenes = nullptr;
  const FrameState fb = buildFrame(b, x);
  const NeuralFrame built = renderNeural(b, fb, p);
  EXPECT_GE(psnr(built.rgb, again.rgb), 60.0);
}

// Same bytes in any TBB arena (the server and hvr bench render inside arenas): Embree's parallel
// BVH builds once made the shell's crossings at shared edges, and so this frame, depend on the
// arena.
TEST(FastSampling, SameBytesInAnyArena) {
  const Avatar& a = defaultAvatar();
  const FrameState fs = buildFrame(a, demoInput());
  NeuralRenderParams p;
  autoFrame(fs, 256, 0.5f * a.cfg.scale, &p.cam, &p.Th);
  p.sampling = Sampling::Fast;
  const NeuralFrame base = renderNeural(a, fs, p);
  for (int threads : {1, 2}) {
    tbb::task_arena arena(threads);
    NeuralFrame f;
    arena.execute([&] { f = renderNeural(a, fs, p); });
    EXPECT_EQ(f.stats.samples, base.stats.samples) << threads << " threads";
    EXPECT_EQ(encodeExr(f.image, ExrCompression::Zip), encodeExr(base.image, ExrCompression::Zip))
        << threads << " threads";
  }
}

TEST(FastSampling, WithoutMarginsFallsBackToBoneBoxes) {
  Avatar a = defaultAvatar();
  a.cfg.shell = ShellMargins{};
  FrameInput in;
  const FrameState fs = buildFrame(a, in);
  NeuralRenderParams p;
  autoFrame(fs, 32, 5.f, &p.cam, &p.Th);
  const NeuralFrame ref = renderNeural(a, fs, p);
  p.sampling = Sampling::Fast;
  p.precision = PrecisionRequest::F32;
  const NeuralFrame fast = renderNeural(a, fs, p);
  EXPECT_EQ(fast.image.attributes.at("sampling"), "fast (bone-box intervals)");
  EXPECT_GE(psnr(fast.rgb, ref.rgb), 70.0)
      << "bone boxes are exact; only early termination differs";
}

// Translations finite in a request but unusable after the metres -> network-units conversion (a
// camera 2e18 m away made Embree abort in mesh mode) are refused by name, on the camera JSON path
// and at the renderer's entry, which every caller (CLI, server, batch) goes through.
TEST(Validation, FarTranslationsAreRefusedByName) {
  auto msgOf = [](const std::function<void()>& f) -> std::string {
    try {
      f();
    } catch (const hvr::Error& e) {
      return e.what();
    }
    return "";
  };
  EXPECT_NE(msgOf([] {
              Camera::fromJson(
                  R"({"fx":480,"fy":480,"cx":8,"cy":8,"width":16,"height":16,"t":[2e18,0,0]})");
            }).find("field 't'[0] is 2e+18 m, expected |t| <= 1000 m"),
            std::string::npos);
  HandPose hp;
  hp.hand.assign(45, 0.f);
  hp.transl = Vec3f(0, 0, 5e3f);
  EXPECT_NE(msgOf([&] { hp.validate(); }).find("field 'transl'[2] is 5000 m"), std::string::npos);
  const Avatar& a = defaultAvatar();
  const FrameState fs = buildFrame(a, FrameInput{});
  NeuralRenderParams p;
  autoFrame(fs, 16, 0.5f * a.cfg.scale, &p.cam, &p.Th);
  NeuralRenderParams far = p;
  far.cam.T = Vec3f(0, 3e38f, 0) * a.cfg.scale;  // +inf after scaling
  EXPECT_NE(msgOf([&] { renderNeural(a, fs, far); }).find("render: camera translation[1]"),
            std::string::npos);
  far = p;
  far.Th = Vec3f(2e4f * a.cfg.scale, 0, 0);
  EXPECT_NE(msgOf([&] { renderNeural(a, fs, far); }).find("render: hand translation[0] is 20000 m"),
            std::string::npos);
  far = p;
  far.cam.R(0, 0) = 2.f;
  EXPECT_NE(
      msgOf([&] { renderNeural(a, fs, far); }).find("render: camera R is not a finite rotation"),
      std::string::npos);
}

// A pose's transl on the neural path, both origins, both hands: with "mano" (smplx's transl) the
// avatar's posed joints land where its own MANO layer (forwardShaped on the state's shaped
// template, the pose it rendered) plus transl puts them - mirrored for a left hand from this right
// avatar - and with "middle_mcp" the posed middle MCP lands at transl; within 1e-5 m. A rendered
// frame's header gives back the transl and origin it was asked for (a header's pose and camera
// re-render the frame).
TEST(TranslOrigin, NeuralHandLandsWhereTheManoLayerPutsIt) {
  const Avatar& a = defaultAvatar();
  const float s = a.cfg.scale;
  for (int k = 0; k < 4; ++k)
    for (Side side : {Side::Right, Side::Left})
      for (TranslOrigin origin : {TranslOrigin::Mano, TranslOrigin::MiddleMcp}) {
        const FrameInput in = heldOutInput(k);
        const Vec3f t(0.03f * float(k) - 0.05f, 0.02f, 0.4f + 0.05f * float(k));
        const HandSide hs(a, in, side);
        const FrameState fs = buildFrame(a, hs.stateInput());
        NeuralRenderParams p;
        p.Th = t * s;
        p.translOrigin = origin;
        hs.intoAvatarWorld(&p, fs);
        Eigen::Matrix<float, 16, 3, Eigen::RowMajor> P;
        for (int j = 0; j < 16; ++j)
          P.row(j) << fs.fullPose[size_t(3 * j)], fs.fullPose[size_t(3 * j + 1)],
              fs.fullPose[size_t(3 * j + 2)];
        const HandOutput mano = forwardShaped(a.hd, fs.shaped, P, Vec3f::Zero());
        const Vec3f mcp = mano.joints.row(a.cfg.centerJoint).transpose();
        for (int j = 0; j < 16; ++j) {
          Vec3f world = (Vec3f(fs.joints.row(j).transpose()) + p.Th) / s;  // the avatar's world
          Vec3f expect = Vec3f(mano.joints.row(j).transpose()) -
                         (origin == TranslOrigin::MiddleMcp ? mcp : Vec3f::Zero());
          if (hs.mirror) {
            world.x() = -world.x();
            expect.x() = -expect.x();
          }
          expect += t;
          EXPECT_LE((world - expect).cwiseAbs().maxCoeff(), 1e-5f)
              << "pose " << k << " " << sideName(side) << " " << translOriginName(origin)
              << " joint " << j;
        }
        if (k == 0) {  // the header: the request's transl and origin
          p.cam.K << 40, 0, 8, 0, 40, 8, 0, 0, 1;
          p.cam.width = p.cam.height = 16;
          p.sampling = Sampling::Fast;
          NeuralFrame fr = renderNeural(a, fs, p);
          hs.finish(&fr, p);
          const nlohmann::json pose = nlohmann::json::parse(fr.image.attributes.at("pose"));
          for (int c = 0; c < 3; ++c)
            EXPECT_NEAR(pose.at("transl").at(size_t(c)).get<float>(), t[c], 1e-6f)
                << translOriginName(origin);
          EXPECT_EQ(pose.at("transl_origin").get<std::string>(), translOriginName(origin));
        }
      }
}

// Colour conventions (docs/formats.md, "Colour"): the EXR holds linear light premultiplied by
// alpha, R = A x linear(c / A) of the network's code value c (the renderer's buffers keep c); the
// PNG holds the straight sRGB colour round(255 c / A); hvr eval's readRgb gives c back; sRGB's
// transfer at known points.
TEST(Colour, LinearExrStraightSrgbPngAndTheNetworksValuesBack) {
  EXPECT_NEAR(linearFromSrgb(0.5f), 0.2140411f, 1e-6f);
  EXPECT_NEAR(linearFromSrgb(0.04045f), 0.04045f / 12.92f, 1e-7f);
  EXPECT_NEAR(srgbFromLinear(0.0031308f), 0.04045f, 1e-5f);
  for (int i = 0; i <= 1000; ++i)
    EXPECT_NEAR(srgbFromLinear(linearFromSrgb(i / 1000.f)), i / 1000.f, 2e-6f) << i;
  const Avatar& a = defaultAvatar();
  const FrameState fs = buildFrame(a, demoInput());
  NeuralRenderParams p;
  autoFrame(fs, 48, 5.f, &p.cam, &p.Th);
  p.sampling = Sampling::Fast;
  const NeuralFrame fr = renderNeural(a, fs, p);
  const Image& img = fr.image;
  ASSERT_TRUE(isLinearColour(img));
  const Channel *R = img.find("R"), *A = img.find("A"), *alb = img.find("albedo.G");
  int edge = 0;
  for (size_t i = 0; i < fr.alpha.size(); ++i) {
    const float al = fr.alpha[i], c = fr.rgb[3 * i];
    const float want = al > 0 ? al * linearFromSrgb(c / al) : linearFromSrgb(c);
    ASSERT_NEAR(R->data[i], want, 1e-6f) << i;
    ASSERT_NEAR(alb->data[i], al > 0 ? al * linearFromSrgb(fr.albedo[3 * i + 1] / al) : 0.f, 1e-6f)
        << i;
    ASSERT_EQ(A->data[i], al);
    edge += al > 0.05f && al < 0.95f;
  }
  EXPECT_GT(edge, 10);  // partial-alpha pixels exercised
  const auto dir =
      std::filesystem::temp_directory_path() / ("hvr_colour_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  writePng((dir / "f.png").string(), img);
  writeExr((dir / "f.exr").string(), img);
  const Image8 png = readImage8((dir / "f.png").string());
  ASSERT_EQ(png.channels, 4);
  int worst = 0;
  for (size_t i = 0; i < fr.alpha.size(); ++i) {
    const float al = fr.alpha[i];
    if (al < 0.02f) continue;  // (a straight colour of almost nothing is noise)
    const int want = int(std::lround(std::clamp(fr.rgb[3 * i] / al, 0.f, 1.f) * 255.f));
    worst = std::max(worst, std::abs(int(png.px[4 * i]) - want));
  }
  EXPECT_LE(worst, 1);  // (rounding of the float round trip at .5)
  const RgbImage back = readRgb((dir / "f.exr").string());
  double maxErr = 0;
  for (size_t i = 0; i < fr.rgb.size(); ++i)
    maxErr = std::max(maxErr, std::abs(double(back.rgb[i]) - fr.rgb[i]));
  EXPECT_LE(maxErr, 1e-5);
  std::filesystem::remove_all(dir);
}
