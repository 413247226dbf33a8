// Conformance against the original HandAvatar code on one frame
// (../shared/conformance/official-case-1). Skipped, with a message, when the folder is absent
// (HVR_CONFORMANCE_DIR overrides the location).
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "core/avatar/avatar.h"
#include "core/formats/npy.h"
#include "core/image/metrics.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"
#include "core/render/proxy_shell.h"
#include "tests/common/common.h"

using namespace hvr;
using hvr::test::maxAbs;
using hvr::test::relErr;

namespace {

std::string caseDir() {
  if (const char* e = std::getenv("HVR_CONFORMANCE_DIR")) return e;
  return std::string(HVR_SOURCE_DIR) + "/../shared/conformance/official-case-1";
}

struct Case {
  Avatar avatar;
  nlohmann::json input;
  TensorFile refs, samples, points;
  std::array<kern::RowMat, 16> partSamples;
  FrameInput frameInput;
};

Case* loadCase() {
  static std::unique_ptr<Case> c;
  static bool tried = false;
  if (tried) return c.get();
  tried = true;
  const std::string d = caseDir();
  if (!std::filesystem::exists(d + "/latest.tar")) return nullptr;
  c = std::make_unique<Case>();
  c->avatar = Avatar::load(d + "/latest.tar");
  std::ifstream f(d + "/input.json");
  c->input = nlohmann::json::parse(f);
  c->refs = readNpz(d + "/frame_refs.npz");
  c->samples = readNpz(d + "/part_samples.npz");
  c->points = readNpz(d + "/pairof_points.npz");
  auto lp = c->samples.get("local_points", {16, 256, 3}).toFloat();
  auto ln = c->samples.get("local_normals", {16, 256, 3}).toFloat();
  for (int k = 0; k < 16; ++k) {
    c->partSamples[size_t(k)].resize(256, 6);
    for (int i = 0; i < 256; ++i)
      for (int j = 0; j < 3; ++j) {
        c->partSamples[size_t(k)](i, j) = lp[size_t((k * 256 + i) * 3 + j)];
        c->partSamples[size_t(k)](i, 3 + j) = ln[size_t((k * 256 + i) * 3 + j)];
      }
  }
  auto pv = c->input["dst_posevec_float32"].get<std::vector<float>>();
  auto root = c->input["root_rotation_axis_angle_cam"].get<std::vector<float>>();
  for (int i = 0; i < 45; ++i) c->frameInput.pose45[i] = pv[size_t(i)];
  c->frameInput.poseHasOffset = true;
  c->frameInput.root = Vec3f(root[0], root[1], root[2]);
  c->frameInput.partSamples = &c->partSamples;
  return c.get();
}

#define REQUIRE_CASE()                                                                             \
  Case* C = loadCase();                                                                            \
  if (!C)                                                                                          \
    GTEST_SKIP() << "conformance data not found at " << caseDir() << " (set HVR_CONFORMANCE_DIR)"; \
  (void)C

}  // namespace

TEST(Conformance, FrameStagesMatchReference) {
  REQUIRE_CASE();
  FrameState fs = buildFrame(C->avatar, C->frameInput);
  auto fp = C->refs.get("full_pose", {48}).toFloat();
  EXPECT_LT(relErr(fs.fullPose.data(), fp), 1e-6);
  auto sv = C->refs.get("shaped_verts", {12337, 3}).toFloat();
  EXPECT_LT(relErr(fs.shaped.data(), sv), 1e-5) << "M_shape offsets + re-centring";
  auto pv = C->refs.get("posed_vertices", {12338, 3}).toFloat();
  EXPECT_LT(relErr(fs.posed.data(), pv), 1e-5) << "posed MANO-HD + seal";
  auto jt = C->refs.get("joints", {21, 3}).toFloat();
  EXPECT_LT(relErr(fs.joints.data(), jt), 1e-5);
  auto bt = C->refs.get("bone_trans", {16, 4, 4}).toFloat();
  std::vector<float> mine;
  for (int k = 0; k < 16; ++k)
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) mine.push_back(fs.boneTrans[size_t(k)](r, c));
  EXPECT_LT(relErr(mine, bt), 1e-5);
  auto bc = C->refs.get("bbox_center", {16, 3}).toFloat(),
       bs = C->refs.get("bbox_size", {16, 3}).toFloat();
  std::vector<float> c2, s2;
  for (int k = 0; k < 16; ++k)
    for (int j = 0; j < 3; ++j) {
      c2.push_back(fs.boxCenter[size_t(k)][j]);
      s2.push_back(fs.boxSize[size_t(k)][j]);
    }
  EXPECT_LT(relErr(c2, bc), 1e-4);
  EXPECT_LT(relErr(s2, bs), 1e-4);
  auto gp = C->refs.get("global_points", {4096, 3}).toFloat();
  EXPECT_LT(relErr(fs.anchors.data(), gp), 1e-5);
  auto lat = readNpy(caseDir() + "/part_latents.npy").toFloat();
  EXPECT_LT(relErr(fs.pairof.z.data(), lat), 1e-4) << "Q_part codes from the injected samples";
  std::printf(
      "rel errors: shaped %.2e posed %.2e joints %.2e bone %.2e boxsize %.2e anchors %.2e latents "
      "%.2e\n",
      relErr(fs.shaped.data(), sv), relErr(fs.posed.data(), pv), relErr(fs.joints.data(), jt),
      relErr(mine, bt), relErr(s2, bs), relErr(fs.anchors.data(), gp),
      relErr(fs.pairof.z.data(), lat));
}

TEST(Conformance, PairOFAtFixedPoints) {
  REQUIRE_CASE();
  FrameState fs = buildFrame(C->avatar, C->frameInput);
  auto pts = C->points.get("points", {4096, 3}).toFloat();
  auto occ = C->points.get("occupancy", {4096}).toFloat();
  auto part = C->points.get("part_occupancy", {16, 4096}).toFloat();
  auto soft = C->points.get("soft_part_occupancy", {16, 4096}).toFloat();
  auto allOut = C->points.get("all_out", {4096}).toInt64();
  const int N = 4096;
  std::vector<float> o(N), s(size_t(N) * 16), p(size_t(N) * 16);
  kern::PairOFScratch scratch;
  kern::PairOFStats stats;
  kern::pairofBatch(C->avatar.pairof, fs.pairof, pts.data(), N, o.data(), s.data(), p.data(),
                    scratch, &stats);
  double eo = 0, ep = 0, es = 0;
  int outMismatch = 0;
  for (int i = 0; i < N; ++i) {
    eo = std::max(eo, double(std::abs(o[size_t(i)] - occ[size_t(i)])));
    bool out = (scratch.inside[size_t(i)] == 0);
    outMismatch += out != bool(allOut[size_t(i)]);
    for (int k = 0; k < 16; ++k) {
      ep = std::max(
          ep, double(std::abs(p[size_t(i) * 16 + size_t(k)] - part[size_t(k) * N + size_t(i)])));
      es = std::max(
          es, double(std::abs(s[size_t(i) * 16 + size_t(k)] - soft[size_t(k) * N + size_t(i)])));
    }
  }
  std::printf(
      "pairof at 4096 points: max |d occupancy| %.2e, part %.2e, soft part %.2e; all_out "
      "mismatches %d; "
      "%lld in box, %lld pair evals\n",
      eo, ep, es, outMismatch, (long long)stats.inBox, (long long)stats.pairEvals);
  EXPECT_EQ(outMismatch, 0);
  EXPECT_LT(eo, 1e-4);
  EXPECT_LT(ep, 1e-4);
  EXPECT_LT(es, 1e-4);
  // k-NN anchors and IDW distances.
  auto gd = C->points.get("gdists", {4096, 4}).toFloat();
  auto gi = C->points.get("gindices", {4096, 4}).toInt64();
  int idxMismatch = 0;
  double ed = 0;
  for (int i = 0; i < N; ++i) {
    int32_t idx[4];
    float d2[4];
    fs.grid.query4(&pts[size_t(3 * i)], idx, d2);
    for (int k = 0; k < 4; ++k) {
      idxMismatch += idx[k] != gi[size_t(4 * i + k)];
      ed = std::max(ed, double(std::abs(std::sqrt(d2[k]) - gd[size_t(4 * i + k)])));
    }
  }
  std::printf("knn: %d index mismatches of %d, max |d dist| %.2e\n", idxMismatch, 4 * N, ed);
  EXPECT_LE(idxMismatch, 8) << "near-ties may flip under reassociation";
  EXPECT_LT(ed, 1e-5);
}

namespace {
NeuralRenderParams referenceParams(const Case& c) {
  NeuralRenderParams p;
  auto K = c.input["K"];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p.cam.K(i, j) = K[size_t(i)][size_t(j)].get<float>();
  p.cam.width = c.input["image_width"].get<int>();
  p.cam.height = c.input["image_height"].get<int>();
  auto th = c.input["Th"].get<std::vector<float>>();
  p.Th = Vec3f(th[0], th[1], th[2]);
  auto bmin = c.input["ray_box_min"].get<std::vector<float>>(),
       bmax = c.input["ray_box_max"].get<std::vector<float>>();
  p.rayBox = std::make_pair(Vec3f(bmin[0], bmin[1], bmin[2]), Vec3f(bmax[0], bmax[1], bmax[2]));
  p.sampling = Sampling::Reference;
  return p;
}
}  // namespace

TEST(Conformance, RayBoxMatchesReference) {
  REQUIRE_CASE();
  NeuralRenderParams p = referenceParams(*C);
  auto mask = C->refs.get("ray_mask", {256, 256}).toInt64();
  auto nearR = C->refs.get("near", {-1}).toFloat(), farR = C->refs.get("far", {-1}).toFloat();
  auto dR = C->refs.get("rays_d", {-1, 3}).toFloat();
  const Mat3f Kinv = p.cam.K.inverse();
  size_t valid = 0, maskMismatch = 0;
  double en = 0, ed = 0;
  for (int v = 0; v < 256; ++v)
    for (int u = 0; u < 256; ++u) {
      Vec3f d = (Kinv.cast<double>() * Eigen::Vector3d(u, v, 1)).cast<float>(), o = Vec3f::Zero();
      float n, f;
      bool ok = referenceRayBox(p.rayBox->first, p.rayBox->second, 0.01f, o, &d, &n, &f);
      bool ref = mask[size_t(v * 256 + u)] != 0;
      maskMismatch += ok != ref;
      if (ok && ref) {
        en = std::max({en, double(std::abs(n - nearR[valid])), double(std::abs(f - farR[valid]))});
        for (int c = 0; c < 3; ++c)
          ed = std::max(ed, double(std::abs(d[c] - dR[3 * valid + size_t(c)])));
      }
      valid += ref;
    }
  std::printf(
      "ray box: %zu valid rays, %zu mask mismatches, max |d near/far| %.2e, max |d dir| %.2e\n",
      valid, maskMismatch, en, ed);
  EXPECT_EQ(valid, size_t(C->input["n_valid_rays"].get<int>()));
  EXPECT_EQ(maskMismatch, 0u);
  EXPECT_LT(en, 1e-5);
  EXPECT_LT(ed, 1e-6);
}

// The full frame with the original's part samples injected: hvr's reference mode reproduces the
// maps.
TEST(Conformance, ReferenceFrameWithInjectedSamples) {
  REQUIRE_CASE();
  FrameState fs = buildFrame(C->avatar, C->frameInput);
  NeuralRenderParams p = referenceParams(*C);
  NeuralFrame fr = renderNeural(C->avatar, fs, p);
  const std::string d = caseDir();
  auto rgb = readNpy(d + "/rgb.npy").toFloat(), alpha = readNpy(d + "/alpha.npy").toFloat();
  auto albedo = readNpy(d + "/albedo.npy").toFloat(), shadow = readNpy(d + "/shadow.npy").toFloat();
  const double pr = psnr(fr.rgb, rgb), pa = psnr(fr.alpha, alpha), pal = psnr(fr.albedo, albedo),
               ps = psnr(fr.illum, shadow);
  std::printf(
      "reference mode vs original (injected samples): PSNR rgb %.1f dB, alpha %.1f, albedo %.1f, "
      "illum %.1f; "
      "max |d| rgb %.2e alpha %.2e albedo %.2e illum %.2e; %lld valid rays, %lld pair evals "
      "(original %d), wall %.0f ms\n",
      pr, pa, pal, ps, maxAbs(fr.rgb, rgb), maxAbs(fr.alpha, alpha), maxAbs(fr.albedo, albedo),
      maxAbs(fr.illum, shadow), (long long)fr.stats.validRays, (long long)fr.stats.pairEvals,
      C->input["pair_evaluations"]["1"].get<int>(), fr.stats.wallMs);
  EXPECT_EQ(fr.stats.validRays, C->input["n_valid_rays"].get<int>());
  // Float reassociation (BLAS vs Eigen, box tests on a boundary, k-NN near-ties) moves a handful of
  // samples; the written tolerance: pair evaluations within 1e-5 relative, PSNR >= 90 dB on every
  // map, and at most 0.05% of the values off by more than 1e-3.
  EXPECT_NEAR(double(fr.stats.pairEvals), C->input["pair_evaluations"]["1"].get<double>(), 25.0);
  auto over = [](const std::vector<float>& a, const std::vector<float>& b) {
    size_t n = 0;
    for (size_t i = 0; i < a.size(); ++i) n += std::abs(a[i] - b[i]) > 1e-3f;
    return n;
  };
  std::printf("values off by > 1e-3: rgb %zu, alpha %zu, albedo %zu, illum %zu\n",
              over(fr.rgb, rgb), over(fr.alpha, alpha), over(fr.albedo, albedo),
              over(fr.illum, shadow));
  EXPECT_GE(pr, 90.0);
  EXPECT_GE(pa, 90.0);
  EXPECT_GE(pal, 90.0);
  EXPECT_GE(ps, 90.0);
  EXPECT_LE(over(fr.rgb, rgb), rgb.size() / 2000);
  EXPECT_LE(over(fr.alpha, alpha), alpha.size() / 2000);
  EXPECT_LE(over(fr.albedo, albedo), albedo.size() / 2000);
  EXPECT_LE(over(fr.illum, shadow), shadow.size() / 2000);
}

// With hvr's own seeded part samples the frame must be as close to the original as the original is
// to itself with another seed (54.2 dB rgb PSNR, full frame, input.json self_variation).
TEST(Conformance, SeededSamplesAsCloseAsTheOriginalToItself) {
  REQUIRE_CASE();
  FrameInput in = C->frameInput;
  in.partSamples = nullptr;
  in.seed = 1;
  FrameState fs = buildFrame(C->avatar, in);
  NeuralFrame fr = renderNeural(C->avatar, fs, referenceParams(*C));
  const std::string d = caseDir();
  auto rgb = readNpy(d + "/rgb.npy").toFloat(), rgb2 = readNpy(d + "/rgb_seed2.npy").toFloat();
  const double self = psnr(rgb2, rgb), mine = psnr(fr.rgb, rgb);
  std::printf("seeded samples: hvr vs original %.2f dB; original seed 2 vs seed 1 %.2f dB\n", mine,
              self);
  EXPECT_GE(mine, self - 1.0);
}

// Mesh-bounded fast sampling on the official checkpoint (a briefly fitted, loose field): calibrate
// its shell, then fast (f32 and auto precision) against reference on the same frame and seed.
TEST(Conformance, FastSamplingWithCalibratedShellAgainstReference) {
  REQUIRE_CASE();
  Avatar a = C->avatar;
  CalibrateOptions opt;
  opt.poses = 12;
  opt.probesPerPose = 2000;
  a.setShell(calibrateShell(a, opt));
  FrameInput in = C->frameInput;
  in.partSamples = nullptr;
  in.seed = 1;
  FrameState fs = buildFrame(a, in);
  NeuralRenderParams p = referenceParams(*C);
  NeuralFrame ref = renderNeural(a, fs, p);
  // A fast render in bf16 runs on a frame state built in bf16 too (what frameStateFor gives it).
  in.precision = resolveGemm(a, Sampling::Fast, PrecisionRequest::Auto).precision;
  const FrameState fsAuto = buildFrame(a, in);
  // The dense-phase interpolation stride and the image-space pixel tolerance this loose field
  // calibrates to (hvr calibrate's second step); without either, with the stride, with both: each
  // must hold the gate.
  ShellMargins m = a.cfg.shell;
  const InterpCalibration ic = calibrateInterpolation(a, 4, 3);
  m.interpStride = ic.stride;
  m.pixelTolerance = ic.pixelTolerance;
  m.boneMargin = ic.boneMargin;  // every configuration below runs with it
  a.setShell(m);
  std::printf("calibrated interpolation stride %d, pixel tolerance %g, bone margin %g mm\n",
              m.interpStride, m.pixelTolerance, 100 * m.boneMargin);
  EXPECT_GE(m.interpStride, 2) << "a smooth, loose field interpolates";
  EXPECT_GT(m.pixelTolerance, 0.f) << "and its image is smooth between neighbouring rays";
  // and, where the CPU has native bf16, whether bf16 holds the 40 dB gate (it does on this field)
  EXPECT_EQ(ic.fastBf16, kern::nativeBf16() ? 1 : -1) << ic.how;
  struct Config {
    int stride;
    float pixel;
  };
  int64_t samples[3] = {};
  int c = 0;
  for (Config cfg : {Config{1, 0.f}, Config{0, 0.f}, Config{0, -1.f}}) {
    for (PrecisionRequest pr : {PrecisionRequest::F32, PrecisionRequest::Auto}) {
      p.sampling = Sampling::Fast;
      p.precision = pr;
      p.fastInterpStride = cfg.stride;
      p.fastPixelTolerance = cfg.pixel;
      NeuralFrame fast = renderNeural(a, pr == PrecisionRequest::Auto ? fsAuto : fs, p);
      const double prgb = psnr(fast.rgb, ref.rgb), pa = psnr(fast.alpha, ref.alpha);
      std::printf(
          "official-case-1 fast (%s, frame state %s, interpolation stride %d, pixel tolerance %g) "
          "vs reference: rgb %.2f dB, alpha %.2f dB; %lld vs %lld "
          "samples, %lld of %lld rays interpolated\n",
          fast.stats.gemm.c_str(), fast.image.attributes.at("frame_precision").c_str(),
          cfg.stride ? cfg.stride : m.interpStride, cfg.pixel < 0 ? m.pixelTolerance : cfg.pixel,
          prgb, pa, (long long)fast.stats.samples, (long long)ref.stats.samples,
          (long long)fast.stats.interpolatedPixels, (long long)fast.stats.validRays);
      EXPECT_GE(prgb, 40.0);
      EXPECT_GE(pa, 40.0);
      samples[c] = fast.stats.samples;
    }
    ++c;
  }
  EXPECT_LT(samples[1], samples[0] * 0.85)
      << "interpolation along the rays must save samples on this field";
  EXPECT_LT(samples[2], samples[1] * 0.75) << "and interpolation between them";
}
