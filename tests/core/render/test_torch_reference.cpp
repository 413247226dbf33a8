// hvr against the independent PyTorch implementation (tools/hvrtools/model.py) on a random avatar
// built at test time on the subdivided default hand (tests/fixtures/make_avatar_fixture.py).
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include <tbb/task_arena.h>
#include "core/avatar/avatar.h"
#include "core/formats/npy.h"
#include "core/hand/pose.h"
#include "core/image/metrics.h"
#include "core/render/frame_cache.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"
#include "tests/common/common.h"

using namespace hvr;
using hvr::test::maxAbs;
using hvr::test::relErr;

namespace {

std::string fixtureDir() {
  if (const char* e = std::getenv("HVR_FIXTURE_DIR")) return e;
  return std::string(HVR_BINARY_DIR) + "/fixtures/avatar";
}

struct Fixture {
  Avatar avatar;
  nlohmann::json input;
  TensorFile refs;
  std::array<kern::RowMat, 16> samples;
  FrameInput in;
};

Fixture& fixture() {
  static std::unique_ptr<Fixture> f;
  if (f) return *f;
  f = std::make_unique<Fixture>();
  const std::string d = fixtureDir();
  f->avatar = Avatar::load(d + "/avatar.safetensors");
  std::ifstream is(d + "/input.json");
  f->input = nlohmann::json::parse(is);
  f->refs = readNpz(d + "/refs.npz");
  const Tensor& ps = f->refs.get("part_samples", {16, 256, 6});
  auto v = ps.toFloat();
  for (int k = 0; k < 16; ++k)
    f->samples[size_t(k)] = Eigen::Map<kern::RowMat>(v.data() + size_t(k) * 256 * 6, 256, 6);
  auto pv = f->input["dst_posevec_float32"].get<std::vector<float>>();
  auto root = f->input["root_rotation_axis_angle_cam"].get<std::vector<float>>();
  for (int i = 0; i < 45; ++i) f->in.pose45[i] = pv[size_t(i)];
  f->in.poseHasOffset = true;
  f->in.root = Vec3f(root[0], root[1], root[2]);
  f->in.partSamples = &f->samples;
  return *f;
}

NeuralRenderParams params(const Fixture& f) {
  NeuralRenderParams p;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p.cam.K(i, j) = f.input["K"][size_t(i)][size_t(j)].get<float>();
  p.cam.width = p.cam.height = f.input["image_width"].get<int>();
  auto th = f.input["Th"].get<std::vector<float>>();
  p.Th = Vec3f(th[0], th[1], th[2]);
  auto a = f.input["ray_box_min"].get<std::vector<float>>(),
       b = f.input["ray_box_max"].get<std::vector<float>>();
  p.rayBox = std::make_pair(Vec3f(a[0], a[1], a[2]), Vec3f(b[0], b[1], b[2]));
  return p;
}

}  // namespace

TEST(TorchReference, FrameStages) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  EXPECT_LT(relErr(fs.fullPose.data(), F.refs.get("full_pose").toFloat()), 1e-6);
  EXPECT_LT(relErr(fs.shaped.data(), F.refs.get("shaped_verts").toFloat()), 1e-4)
      << "deformer offsets";
  EXPECT_LT(relErr(fs.posed.data(), F.refs.get("posed_vertices").toFloat()), 1e-4);
  EXPECT_LT(relErr(fs.joints.data(), F.refs.get("joints").toFloat()), 1e-4);
  std::vector<float> bt, bc, bs;
  for (int k = 0; k < 16; ++k) {
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) bt.push_back(fs.boneTrans[size_t(k)](r, c));
    for (int j = 0; j < 3; ++j) {
      bc.push_back(fs.boxCenter[size_t(k)][j]);
      bs.push_back(fs.boxSize[size_t(k)][j]);
    }
  }
  EXPECT_LT(relErr(bt.data(), F.refs.get("bone_trans").toFloat()), 1e-4);
  EXPECT_LT(relErr(bc.data(), F.refs.get("bbox_center").toFloat()), 1e-4);
  EXPECT_LT(relErr(bs.data(), F.refs.get("bbox_size").toFloat()), 1e-4);
  EXPECT_LT(relErr(fs.anchors.data(), F.refs.get("global_points").toFloat()), 1e-4);
  EXPECT_LT(relErr(fs.pairof.z.data(), F.refs.get("part_latents").toFloat()), 1e-4) << "part codes";
}

TEST(TorchReference, OccupancyAndShadingAtGivenPoints) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  auto pts = F.refs.get("points", {-1, 3}).toFloat();
  const int N = int(pts.size() / 3);
  std::vector<float> occ(static_cast<size_t>(N)), soft(size_t(N) * 16), part(size_t(N) * 16);
  kern::PairOFScratch s;
  kern::pairofBatch(F.avatar.pairof, fs.pairof, pts.data(), N, occ.data(), soft.data(), part.data(),
                    s, nullptr);
  EXPECT_LT(relErr(occ.data(), F.refs.get("occupancy").toFloat()), 1e-4);
  EXPECT_LT(relErr(part.data(), F.refs.get("part_occupancy").toFloat()), 1e-4);
  EXPECT_LT(relErr(soft.data(), F.refs.get("soft_part_occupancy").toFloat()), 1e-4);
  auto D = F.refs.get("shade_D", {N, 16}).toFloat();
  std::vector<float> alb(static_cast<size_t>(3 * N)), ill(static_cast<size_t>(N));
  kern::SelfScratch ss;
  kern::shadeBatch(F.avatar.self, fs.self, fs.grid, pts.data(), D.data(), N, alb.data(), ill.data(),
                   ss, nullptr);
  EXPECT_LT(relErr(alb.data(), F.refs.get("albedo_at").toFloat()), 1e-4);
  EXPECT_LT(relErr(ill.data(), F.refs.get("illum_at").toFloat()), 1e-4);
}

TEST(TorchReference, SmallReferenceFrameWithin1e3) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  NeuralFrame fr = renderNeural(F.avatar, fs, params(F));
  auto mask = F.refs.get("ray_mask").toInt64();
  size_t mm = 0;
  for (size_t i = 0; i < mask.size(); ++i) mm += bool(mask[i]) != bool(fr.rayMask[i]);
  EXPECT_EQ(mm, 0u);
  const double er = maxAbs(fr.rgb, F.refs.get("rgb").toFloat()),
               ea = maxAbs(fr.alpha, F.refs.get("alpha").toFloat());
  const double eb = maxAbs(fr.albedo, F.refs.get("albedo").toFloat()),
               ei = maxAbs(fr.illum, F.refs.get("illum").toFloat());
  std::printf(
      "64x64 frame vs PyTorch: max |d| rgb %.2e alpha %.2e albedo %.2e illum %.2e (%lld valid "
      "rays)\n",
      er, ea, eb, ei, (long long)fr.stats.validRays);
  EXPECT_LT(er, 1e-3);
  EXPECT_LT(ea, 1e-3);
  EXPECT_LT(eb, 1e-3);
  EXPECT_LT(ei, 1e-3);
}

namespace {
NeuralRenderParams smallParams(const Fixture& f, int size) {
  NeuralRenderParams p = params(f);
  const float s = float(size) / float(p.cam.width);
  p.cam.K(0, 0) *= s;
  p.cam.K(1, 1) *= s;
  p.cam.K(0, 2) *= s;
  p.cam.K(1, 2) *= s;
  p.cam.width = p.cam.height = size;
  return p;
}
}  // namespace

TEST(Kernels, BatchedPairOFMatchesScalarReference) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  auto pts = F.refs.get("points", {-1, 3}).toFloat();
  const int N = 512;
  std::vector<float> occ(static_cast<size_t>(N)), soft(size_t(N) * 16), part(size_t(N) * 16);
  kern::PairOFScratch s;
  kern::PairOFStats st;
  kern::pairofBatch(F.avatar.pairof, fs.pairof, pts.data(), N, occ.data(), soft.data(), part.data(),
                    s, &st);
  EXPECT_GT(st.pairEvals, 0);
  EXPECT_LT(st.slotEvals, 2 * st.pairEvals) << "item 6 should skip some slots";
  double e = 0;
  for (int i = 0; i < N; ++i) {
    float o, so[16], pa[16];
    kern::pairofScalar(F.avatar.pairof, fs.pairof, &pts[size_t(3 * i)], &o, so, pa);
    e = std::max(e, double(std::abs(o - occ[size_t(i)])));
    for (int k = 0; k < 16; ++k) {
      e = std::max(e, double(std::abs(so[k] - soft[size_t(16 * i + k)])));
      e = std::max(e, double(std::abs(pa[k] - part[size_t(16 * i + k)])));
    }
  }
  EXPECT_LT(e, 2e-5) << "batched (shared partial products) vs scalar per-sample reference";
}

TEST(Kernels, AnchorGridIsExact) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  auto pts = F.refs.get("points", {-1, 3}).toFloat();
  for (size_t i = 0; i < pts.size() / 3; ++i) {
    int32_t a[4], b[4];
    float da[4], db[4];
    fs.grid.query4(&pts[3 * i], a, da);
    kern::knn4Brute(fs.anchors.data(), int(fs.anchors.rows()), &pts[3 * i], b, db);
    for (int k = 0; k < 4; ++k) {
      ASSERT_EQ(a[k], b[k]) << "point " << i;
      ASSERT_EQ(da[k], db[k]);
    }
  }
  // Far outside the hand as well.
  float far[3] = {30.f, -20.f, 5.f};
  int32_t a[4], b[4];
  float da[4], db[4];
  fs.grid.query4(far, a, da);
  kern::knn4Brute(fs.anchors.data(), int(fs.anchors.rows()), far, b, db);
  for (int k = 0; k < 4; ++k) EXPECT_EQ(a[k], b[k]);
}

TEST(NeuralRender, DeterministicBytesAcrossRunsAndThreads) {
  Fixture& F = fixture();
  FrameInput in = F.in;
  in.partSamples = nullptr;
  in.seed = 42;
  std::vector<uint8_t> bytes[3];
  for (int run = 0; run < 3; ++run) {
    tbb::task_arena arena(run == 2 ? 1 : 2);
    arena.execute([&] {
      FrameState fs = buildFrame(F.avatar, in);
      NeuralFrame fr = renderNeural(F.avatar, fs, smallParams(F, 32));
      bytes[run] = encodeExr(fr.image, ExrCompression::Zip);
    });
  }
  EXPECT_EQ(bytes[0], bytes[1]);
  EXPECT_EQ(bytes[0], bytes[2]) << "1 thread vs 2 threads";
  in.seed = 43;
  FrameState fs = buildFrame(F.avatar, in);
  EXPECT_NE(encodeExr(renderNeural(F.avatar, fs, smallParams(F, 32)).image, ExrCompression::Zip),
            bytes[0])
      << "the seed matters";
}

TEST(NeuralRender, TextureEdits) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  NeuralRenderParams p = smallParams(F, 32);
  NeuralFrame base = renderNeural(F.avatar, fs, p);
  // Light: illumination and the foreground colour scale by exactly 1.5 (background is black).
  p.edit.lightScale = 1.5f;
  NeuralFrame lit = renderNeural(F.avatar, fs, p);
  double fg = 0;
  for (size_t i = 0; i < base.illum.size(); ++i) {
    EXPECT_EQ(lit.illum[i], 1.5f * base.illum[i]);
    EXPECT_EQ(lit.alpha[i], base.alpha[i]);
    for (int c = 0; c < 3; ++c) EXPECT_EQ(lit.rgb[3 * i + c], 1.5f * base.rgb[3 * i + c]);
    fg += base.alpha[i];
  }
  EXPECT_GT(fg, 10.0);
  // Shadow: thumb bones' directed occupancy zeroed: alpha and albedo unchanged, illumination
  // changes.
  p.edit = {};
  p.edit.shadowMask = (1u << 13) | (1u << 14) | (1u << 15) | 1u;
  NeuralFrame sh = renderNeural(F.avatar, fs, p);
  double dIllum = 0;
  for (size_t i = 0; i < base.alpha.size(); ++i) {
    EXPECT_EQ(sh.alpha[i], base.alpha[i]);
    for (int c = 0; c < 3; ++c) EXPECT_EQ(sh.albedo[3 * i + c], base.albedo[3 * i + c]);
    dIllum = std::max(dIllum, double(std::abs(sh.illum[i] - base.illum[i])));
  }
  EXPECT_GT(dIllum, 1e-4) << "the shadow mask must change the illumination";
  // Albedo target mean (alpha-weighted foreground mean), with and without the clamp.
  for (bool clamp : {false, true}) {
    p.edit = {};
    p.edit.albedoTargetMean = Vec3f(0.62f, 0.45f, 0.38f);
    p.edit.albedoClamp = clamp;
    NeuralFrame al = renderNeural(F.avatar, fs, p);
    Eigen::Vector3d s = Eigen::Vector3d::Zero();
    double A = 0;
    for (size_t i = 0; i < al.alpha.size(); ++i) {
      for (int c = 0; c < 3; ++c)
        s[c] += al.albedo[3 * i + c];  // background is black: the map is sum w a
      A += al.alpha[i];
    }
    Eigen::Vector3d mean = s / A;
    EXPECT_NEAR(mean[0], 0.62, 1e-3) << "clamp " << clamp;
    EXPECT_NEAR(mean[1], 0.45, 1e-3);
    EXPECT_NEAR(mean[2], 0.38, 1e-3);
    for (size_t i = 0; i < al.alpha.size(); ++i) EXPECT_EQ(al.alpha[i], base.alpha[i]);
  }
}

TEST(NeuralRender, FastModeQualityAgainstReference) {
  Fixture& F = fixture();
  FrameState fs = buildFrame(F.avatar, F.in);
  NeuralRenderParams p = params(F);
  NeuralFrame ref = renderNeural(F.avatar, fs, p);
  p.sampling = Sampling::Fast;
  p.fastSamples = 64;
  // What this test checks is the termination bound, so it pins the settings the bound is about: T <
  // 1e-4 without closing, coarse stride 2. The defaults (1e-2 with closing, stride 3) are
  // approximations judged on trained avatars (test_fast_paths: held-out poses of the default
  // avatar; test_conformance: official-case-1); on this random field stride 3 gives 58.8 dB, stride
  // 2 88 dB.
  p.fastTermination = 1e-4f;
  p.fastClose = false;
  p.coarseStride = 2;
  NeuralFrame fast = renderNeural(F.avatar, fs, p);
  const double db = psnr(fast.rgb, ref.rgb);
  std::printf(
      "fast (64-sample grid, early termination) vs reference: rgb PSNR %.2f dB, samples %lld vs "
      "%lld\n",
      db, (long long)fast.stats.samples, (long long)ref.stats.samples);
  EXPECT_GT(db, 70.0) << "early termination at T < 1e-4 bounds the per-pixel error";
}

TEST(FrameCache, ReusesStatePerPoseAndEvicts) {
  Fixture& F = fixture();
  FrameCache cache(2);
  FrameInput in = F.in;
  in.partSamples = nullptr;
  in.seed = 1;
  auto a = cache.get(F.avatar, in);
  auto b = cache.get(F.avatar, in);
  EXPECT_EQ(a.get(), b.get());
  FrameInput in2 = in;
  in2.seed = 2;
  auto c = cache.get(F.avatar, in2);
  EXPECT_NE(c.get(), a.get());
  EXPECT_NE(c->pairof.z(0, 0), a->pairof.z(0, 0)) << "another seed draws other part samples";
  FrameInput in3 = in;
  in3.root.x() += 0.1f;
  cache.get(F.avatar, in3);  // evicts the least recently used (seed 1)
  EXPECT_NE(cache.get(F.avatar, in).get(), a.get());
  EXPECT_EQ(cache.hits(), 1u);
  EXPECT_EQ(cache.misses(), 4u);
  // The state's precision is part of the key: a bf16 state (fast renders in bf16) is another
  // state, its products rounded, its pose and samples the same.
  FrameInput inB = in;
  inB.precision = kern::Precision::BF16;
  auto f = cache.get(F.avatar, in);
  auto g = cache.get(F.avatar, inB);
  EXPECT_NE(f.get(), g.get());
  EXPECT_EQ(g->input.precision, kern::Precision::BF16);
  EXPECT_EQ(g->fullPose, f->fullPose);
  EXPECT_EQ(g->partSamples[3].rows(), f->partSamples[3].rows());
  if (kern::nativeBf16()) {
    // Q_part in bf16: close to f32 (relative rounding 2^-8 per product input), not equal.
    const double dz = (g->pairof.z - f->pairof.z).cwiseAbs().maxCoeff(),
                 sz = f->pairof.z.cwiseAbs().maxCoeff();
    EXPECT_GT(dz, 0.0);
    EXPECT_LT(dz, 0.05 * sz) << "Q_part codes in bf16 within 5 % of the largest code value";
  }
  EXPECT_EQ(g->posed, f->posed) << "the posed mesh is f32 whatever the precision (framing, proxy)";
}

// Poses as smplx's MANO layer takes them (hand_pose as (15, 3) rows, batched global_orient and
// betas, flat_hand_mean true and false, transl) against tools/hvrtools/mano_layer.py, a PyTorch
// MANO layer (float64) on the default hand (tests/fixtures/make_mano_layer_fixture.py): hvr's
// forward kinematics, with transl as smplx's (the default "transl_origin": "mano"), puts the 16
// joints and the vertices where that layer does, within 1e-5 m (float32 against float64: the
// fixture's largest error is ~1e-6).
TEST(ManoLayer, JointsAndVerticesMatchTheTorchLayerInBothConventions) {
  const HandModel hand =
      HandModel::load(std::string(HVR_SOURCE_DIR) + "/assets/hands/webxr_right.hand.safetensors");
  std::ifstream is(std::string(HVR_BINARY_DIR) + "/fixtures/mano_layer.json");
  ASSERT_TRUE(is) << "fixture mano_layer.json missing (ctest runs fixture.mano_layer)";
  const nlohmann::json fx = nlohmann::json::parse(is);
  ASSERT_EQ(fx.at("poses").size(), 12u);
  int mean = 0;
  double worst = 0;
  for (const auto& item : fx.at("poses")) {
    const HandPose pose = HandPose::fromJson(item.at("pose").dump(), "fixture pose");
    EXPECT_EQ(pose.translOrigin, TranslOrigin::Mano);
    mean += pose.convention == PoseConvention::MeanRelative;
    const HandOutput o = forwardHand(hand, pose.fullPose(hand), pose.betaVector(hand), pose.transl);
    for (int k = 0; k < 16; ++k)
      for (int c = 0; c < 3; ++c) {
        const double e = std::abs(double(o.joints(k, c)) -
                                  item.at("joints").at(size_t(k)).at(size_t(c)).get<double>());
        worst = std::max(worst, e);
        EXPECT_LE(e, 1e-5) << "joint " << k << " axis " << c;
      }
    for (const auto& [v, xyz] : item.at("vertices").items())
      for (int c = 0; c < 3; ++c) {
        const double e =
            std::abs(double(o.vertices(std::stoi(v), c)) - xyz.at(size_t(c)).get<double>());
        worst = std::max(worst, e);
        EXPECT_LE(e, 1e-5) << "vertex " << v << " axis " << c;
      }
    // The mesh preview's path (posedHandMesh) is the same forward pass, sealed.
    MatX3i faces;
    const MatX3f V = posedHandMesh(hand, pose, &faces);
    EXPECT_LE((V.topRows(hand.numVertices()) - o.vertices).cwiseAbs().maxCoeff(), 1e-6f);
  }
  EXPECT_EQ(mean, 6);  // both conventions were exercised
  std::printf("worst joint / vertex error against the PyTorch MANO layer: %.2e m\n", worst);
}
