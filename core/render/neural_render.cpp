// The neural frame renderer (handavatar-reference.md 1 and 4), stage by stage: 0 validate the
// request, 1 each tile's rays and sample intervals (proxy shell, bone boxes), 2-5 the tile march
// (PairOF in batched chunks, transmittance, SELF shading of the samples that matter, image-space
// interpolation), 6 the film (edits, layers, EXR attributes); then the camera/framing helpers and
// the left-hand mirroring. Why one file of ~1,700 lines: the stages share internal types
// (FrameSetup, FrameBuffers, RayState, TileMarch, ThreadScratch) that are not API, and splitting
// would move them into a header that every stage includes; the "Stage N" comments mark the
// sections.
#include "core/render/neural_render.h"

#include <embree3/rtcore.h>
#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/task_group.h>
#include <nlohmann/json.hpp>

#include <malloc.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <memory>
#include <mutex>

#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/geometry/camera.h"
#include "core/geometry/embree_mesh.h"
#include "core/image/image_io.h"
#include "core/image/metrics.h"
#include "core/render/proxy_shell.h"
#include "kernels/composite.h"
#include "kernels/shading.h"

namespace hvr {

namespace {

// The per-batch scratch matrices change size every batch: keep glibc from returning them to the
// kernel (mmap/munmap + page faults were a fifth of a fast frame).
const bool kMallocTuned = [] {
  mallopt(M_MMAP_THRESHOLD, 256 << 20);
  mallopt(M_TRIM_THRESHOLD, 512 << 20);
  return true;
}();

using Clock = std::chrono::steady_clock;

constexpr int kWave = 8;      // samples per ray evaluated together (early termination granularity)
constexpr int kWaveFast = 1;  // fast mode: rays end a sample or two into the surface, and a coarse
                              // sample that triggers the refinement discards the ones after it
constexpr int kMaxBatch = 4096;   // points per PairOF batch
constexpr int kShadeBatch = 256;  // shading requests gathered before SELF runs (TileMarch::run)

struct Shaded {
  int32_t pixel;
  float w, t, s;
  float a[3];
};

// Whether t lies in one of the n intervals [lo[k], hi[k]].
inline bool inIntervals(float t, int n, const float* lo, const float* hi) {
  for (int k = 0; k < n; ++k)
    if (t >= lo[k] && t <= hi[k]) return true;
  return false;
}

struct RayState {
  int pixel;
  Vec3f o, d;
  float near, far;
  int i0 = 0, i1 = 0;  // sample index range to evaluate
  int cur = 0;         // next sample index to consider
  // fast mode with a shell: intervals [iv0, iv1] of t to evaluate (-1 = all of i0..i1)
  int nIv = -1;
  float iv0[ProxyShell::kMaxIntervals], iv1[ProxyShell::kMaxIntervals];
  bool wants(float t) const { return nIv < 0 || inIntervals(t, nIv, iv0, iv1); }
  // ... and those of the coarse phase's guard (FrameSetup::guard), each grown by one grid spacing
  // (setupRays; nPv < 0 = none): a coarse ray evaluates every sample in them.
  int nPv = -1;
  float pv0[ProxyShell::kMaxIntervals], pv1[ProxyShell::kMaxIntervals];
  bool nearGuard(float t) const { return inIntervals(t, nPv, pv0, pv1); }
  kern::RayAccum acc;
  bool done = false;
  // Coarse-then-refine (fast mode): every stride-th wanted sample until one exceeds the trigger
  // alpha; then the skipped samples since the last coarse one (the back-fill), the trigger sample
  // itself (stashed, composited after the back-fill) and every sample from there on.
  bool coarse = false;
  int wantedSeen = 0;  // wanted samples passed during the coarse phase
  // dense samples in a row at or below the trigger (back to coarse at fastRecoarsen)
  int quiet = 0;
  int lastCoarse = -1;           // index of the last composited coarse sample
  int backFrom = 0, backTo = 0;  // back-fill range still to take
  bool stash = false,
       triggered = false;  // triggered: this round's later samples of the ray are discarded
  int stashIdx = 0;
  float stashAlpha = 0, stashT = 0, stashX[3] = {}, stashSoft[16] = {};
  float mergedW = 0;  // fast mode: colour weight merged into earlier shaded samples (shade merging)
  int lastShaded = -1;  // fast mode: index of the ray's latest shaded sample in its tile's list
  // Interpolated dense phase (fast mode): the last evaluated, composited sample; an anchor taken
  // interpStride samples ahead of it; the samples between them are interpolated or, where the field
  // changes too much between the two, evaluated (the anchor waits in the stash meanwhile).
  int lastIdx = -1, lastEntry = -1;
  float lastAlpha = 0, lastSoft[16] = {};
  int anchorIdx = -1;
  // Image-space interpolation: the weighted directed occupancy of the ray's shaded samples (what a
  // neighbour shaded from this ray's geometry takes).
  float dSum[16] = {}, dW = 0;
};

struct ThreadScratch {
  kern::PairOFScratch pof;
  kern::SelfScratch self;
  std::vector<float> x, occ, soft, shadeX, shadeD, alb, ill;
  std::vector<int> sampleRay, sampleIdx;
  std::vector<float> sampleT;
  NeuralRenderStats st;
};

// SELF on the m samples in S.shadeX / S.shadeD: each one's illumination and albedo into dst[0..m)
// and the work into the thread's shading stats (its time is the caller's to count).
void shadeScratch(const Avatar& a, const FrameState& fs, ThreadScratch& S, int m, Shaded* dst) {
  S.alb.resize(size_t(3 * m));
  S.ill.resize(size_t(m));
  double macs = 0;
  kern::shadeBatch(a.self, fs.self, fs.grid, S.shadeX.data(), S.shadeD.data(), m, S.alb.data(),
                   S.ill.data(), S.self, &macs);
  for (int i = 0; i < m; ++i) {
    dst[i].s = S.ill[size_t(i)];
    for (int c = 0; c < 3; ++c) dst[i].a[c] = S.alb[size_t(3 * i + c)];
  }
  S.st.shading.macs += macs;
  S.st.shading.samples += m;
  S.st.shaded += m;
}

inline float linspace01(int i, int n) {
  // torch.linspace(0, 1, n) in float32: the first half from the start, the second from the end.
  const float step = 1.f / float(n - 1);
  return i < n / 2 ? step * float(i) : 1.f - step * float(n - 1 - i);
}

bool boneBoxInterval(const FrameState& fs, const Vec3f& oN, const Vec3f& d, float* t0, float* t1) {
  float lo = std::numeric_limits<float>::infinity(), hi = -lo;
  for (int k = 0; k < 16; ++k) {
    const auto& b = fs.pairof.bones[size_t(k)];
    const Vec3f ob = b.R.transpose() * (oN - b.J) - b.c, db = b.R.transpose() * d;
    float a0 = -std::numeric_limits<float>::infinity(), a1 = -a0;
    bool ok = true;
    for (int ax = 0; ax < 3 && ok; ++ax) {
      if (std::abs(db[ax]) < 1e-12f) {
        ok = std::abs(ob[ax]) < b.half[ax];
        continue;
      }
      float u0 = (-b.half[ax] - ob[ax]) / db[ax], u1 = (b.half[ax] - ob[ax]) / db[ax];
      if (u0 > u1) std::swap(u0, u1);
      a0 = std::max(a0, u0);
      a1 = std::min(a1, u1);
      ok = a0 < a1;
    }
    if (ok && a1 > 0) {
      lo = std::min(lo, std::max(a0, 0.f));
      hi = std::max(hi, a1);
    }
  }
  if (!(lo < hi)) return false;
  *t0 = lo;
  *t1 = hi;
  return true;
}

// The sealed posed proxy (MANO-HD mesh) seen through one pixel: the first hit's ray parameter (+inf
// on a miss), its camera-space normal facing the camera and, where `region` is given (per sealed
// vertex: dominant bone, 16 = wrist cap), the region of the hit's nearest vertex (-1 on a miss).
struct ProxyHit {
  float t = std::numeric_limits<float>::infinity();
  float n[3] = {0, 0, 0};
  int region = -1;
};
ProxyHit traceProxy(RTCScene scene, const NeuralCamera& cam, const Mat3f& Kinv, const Vec3f& origin,
                    const Vec3f& Th, int pixel, const MatX3i* faces = nullptr,
                    const std::vector<uint8_t>* region = nullptr) {
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  const int u = pixel % cam.width, v = pixel / cam.width;
  const Vec3f d = cam.R.transpose() * (Kinv * Vec3f(float(u), float(v), 1.f));
  const Vec3f o = origin - Th;
  RTCRayHit rh = makeRayHit(o, d, 0.f);
  rtcIntersect1(scene, &ctx, &rh);
  ProxyHit h;
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) return h;
  h.t = rh.ray.tfar;
  if (faces && region && rh.hit.primID < unsigned(faces->rows())) {
    // barycentrics (u, v) weigh vertices 1 and 2
    const float b[3] = {1.f - rh.hit.u - rh.hit.v, rh.hit.u, rh.hit.v};
    const int c = b[0] >= b[1] && b[0] >= b[2] ? 0 : b[1] >= b[2] ? 1 : 2;
    const int v = (*faces)(int(rh.hit.primID), c);
    if (v >= 0 && size_t(v) < region->size()) h.region = (*region)[size_t(v)];
  }
  Vec3f n(rh.hit.Ng_x, rh.hit.Ng_y, rh.hit.Ng_z);
  n.normalize();
  if (n.dot(d) > 0) n = -n;
  const Vec3f nc = cam.R * n;
  for (int c = 0; c < 3; ++c) h.n[c] = nc[c];
  return h;
}

// Camera-space normals of the sealed posed proxy (Embree, one ray per pixel with alpha > 0; 0
// elsewhere); pixels whose hit was traced already (image-space interpolation) reuse it.
std::vector<float> proxyNormals(const FrameState& fs, const NeuralCamera& cam, const Vec3f& Th,
                                const std::vector<float>& alpha,
                                const std::vector<ProxyHit>& traced,
                                const std::vector<uint8_t>& tracedDone) {
  const size_t np = alpha.size();
  const Mat3f Kinv = cam.K.inverse();
  const Vec3f origin = -cam.R.transpose() * cam.T;
  std::vector<float> nrm(3 * np, 0.f);
  const std::shared_ptr<const EmbreeMesh> mesh = sealedProxyScene(fs);
  const RTCScene scene = mesh->scene();
  tbb::parallel_for(tbb::blocked_range<size_t>(0, np, 1024),
                    [&](const tbb::blocked_range<size_t>& r) {
                      for (size_t i = r.begin(); i < r.end(); ++i) {
                        if (alpha[i] <= 0) continue;
                        const ProxyHit h = !tracedDone.empty() && tracedDone[i]
                                               ? traced[i]
                                               : traceProxy(scene, cam, Kinv, origin, Th, int(i));
                        for (int c = 0; c < 3; ++c) nrm[3 * i + size_t(c)] = h.n[c];
                      }
                    });
  return nrm;
}

std::string formatG(float v) {
  char b[32];
  std::snprintf(b, sizeof b, "%g", double(v));
  return b;
}

// A frame's camera in its header: worldToCamera / worldToNDC as the mesh preview writes them and
// hvr/camera in the camera-JSON format (pixels, metres): the camera that ran.
void setFrameCamera(const NeuralCamera& cam, float scale, Image* img) {
  Camera c;
  c.fx = cam.K(0, 0);
  c.fy = cam.K(1, 1);
  c.cx = cam.K(0, 2);
  c.cy = cam.K(1, 2);
  c.width = cam.width;
  c.height = cam.height;
  c.R = cam.R;
  c.t = cam.T / scale;
  setCameraAttributes(c, img);
  img->attributes["camera"] = c.toJson();
}

// hvr/pose: a pose object (docs/formats.md) of what ran, the hand translation in metres as `origin`
// reads it (a pose file with this header's pose and camera renders the same frame).
nlohmann::json poseJson(const FrameInput& in, const Vec3f& transl, TranslOrigin origin) {
  nlohmann::json pose = {{"hand_pose", std::vector<float>(in.pose45.data(), in.pose45.data() + 45)},
                         {"global_orient", {in.root.x(), in.root.y(), in.root.z()}},
                         {"transl", {transl.x(), transl.y(), transl.z()}},
                         {"transl_origin", translOriginName(origin)}};
  if (in.poseHasOffset)
    pose["comment"] = "hand_pose includes the avatar's pose_offset (network input)";
  return pose;
}

// The film: per-pixel buffers -> EXR layers (RGBA, albedo, illumination, depth, normals, optional
// per-bone occupancy) and the camera attributes (metres, as the mesh preview writes them).
void writeFilm(NeuralFrame& fr, const std::vector<float>& depth, const std::vector<float>& nrm,
               const std::vector<float>* boneOcc, const NeuralCamera& cam, float scale,
               const Vec3f& background) {
  const int W = cam.width, H = cam.height;
  const size_t np = size_t(W) * size_t(H);
  Image& img = fr.image;
  img.width = W;
  img.height = H;
  auto layer = [&](const char* name, PixelType type, const std::vector<float>& src, int stride,
                   int off) {
    Channel& c = img.add(name, type);
    for (size_t i = 0; i < np; ++i) c.data[i] = src[i * size_t(stride) + size_t(off)];
  };
  // The network's colours are sRGB code values (it was trained on 8-bit photographs / 255, and its
  // buffers fr.rgb / fr.albedo stay so), composited over black: premultiplied. The EXR holds linear
  // light premultiplied by alpha, as EXR readers expect: A x decode(c / A); the PNG preview
  // (straight alpha) is encode(linear / A) = c / A (docs/formats.md, "Colour"). Over a coloured
  // background (the conformance inputs' bgcolor) the frame is an opaque composite and each value is
  // decoded on its own.
  const bool premultiplied = background.isZero();
  auto colour = [&](const char* name, const std::vector<float>& src, int off) {
    Channel& c = img.add(name, PixelType::Float);
    for (size_t i = 0; i < np; ++i) {
      c.data[i] = linearFromCode(src[i * 3 + size_t(off)], fr.alpha[i], premultiplied);
    }
  };
  colour("R", fr.rgb, 0);
  colour("G", fr.rgb, 1);
  colour("B", fr.rgb, 2);
  layer("A", PixelType::Float, fr.alpha, 1, 0);
  colour("albedo.R", fr.albedo, 0);
  colour("albedo.G", fr.albedo, 1);
  colour("albedo.B", fr.albedo, 2);
  img.attributes["colour"] = kLinearRec709;
  if (!premultiplied)
    img.attributes["alpha"] = "coverage only: R, G, B are composited over the background " +
                              std::to_string(background.x()) + ", " +
                              std::to_string(background.y()) + ", " +
                              std::to_string(background.z()) + " (code values)";
  layer("illum.Y", PixelType::Float, fr.illum, 1, 0);
  layer("Z", PixelType::Float, depth, 1, 0);
  layer("N.X", PixelType::Half, nrm, 3, 0);
  layer("N.Y", PixelType::Half, nrm, 3, 1);
  layer("N.Z", PixelType::Half, nrm, 3, 2);
  if (boneOcc)
    for (int k = 0; k < 16; ++k) {
      char name[16];
      std::snprintf(name, sizeof name, "occ.b%02d", k);
      layer(name, PixelType::Half, *boneOcc, 16, k);
    }
  setFrameCamera(cam, scale, &img);
}

}  // namespace

bool parsePrecision(const std::string& s, PrecisionRequest* out) {
  if (s == "f32")
    *out = PrecisionRequest::F32;
  else if (s == "bf16")
    *out = PrecisionRequest::BF16;
  else if (s == "auto")
    *out = PrecisionRequest::Auto;
  else
    return false;
  return true;
}

kern::GemmConfig resolveGemm(const Avatar& a, Sampling sampling, PrecisionRequest req) {
  kern::GemmConfig c;
  const bool bf = sampling == Sampling::Fast && kern::nativeBf16() &&
                  (req == PrecisionRequest::BF16 ||
                   (req == PrecisionRequest::Auto && a.cfg.shell.fastBf16 != 0));
  c.precision = bf ? kern::Precision::BF16 : kern::Precision::F32;
  c.backend = kern::bestBackend(c.precision);
  return c;
}

const char* autoPrecisionText(int fastBf16) {
  return fastBf16 < 0
             ? "bf16 where the CPU has it (bf16 not measured: calibrated without native bf16)"
         : fastBf16 > 0 ? "bf16 where the CPU has it (measured to hold the 40 dB gate)"
                        : "f32 (bf16 measured to fail the 40 dB gate on this avatar)";
}

bool referenceRayBox(const Vec3f& bmin, const Vec3f& bmax, float pad, const Vec3f& o, Vec3f* d,
                     float* near, float* far) {
  const Vec3f lo = bmin - Vec3f::Constant(pad), hi = bmax + Vec3f::Constant(pad);
  for (int a = 0; a < 3; ++a)
    if (std::abs((*d)[a]) < 1e-5f) (*d)[a] = 1e-5f;
  const float eps = 1e-6f;
  Vec3f pts[6];
  int n = 0;
  for (int plane = 0; plane < 6; ++plane) {
    const int ax = plane % 3;
    const float bound = plane < 3 ? lo[ax] : hi[ax];
    const float t = (bound - o[ax]) / (*d)[ax];
    const Vec3f p = Vec3f(t * d->x(), t * d->y(), t * d->z()) + o;
    bool in = true;
    for (int a = 0; a < 3; ++a) in = in && p[a] >= lo[a] - eps && p[a] <= hi[a] + eps;
    if (in) pts[n < 6 ? n : 5] = p, ++n;
  }
  if (n != 2) return false;
  const float nd = d->norm();
  const float d0 = (pts[0] - o).norm() / nd, d1 = (pts[1] - o).norm() / nd;
  *near = std::min(d0, d1);
  *far = std::max(d0, d1);
  return true;
}

void autoFrame(const FrameState& fs, int size, float distance, NeuralCamera* cam, Vec3f* Th) {
  autoFrameUnion({&fs}, {false}, size, distance, cam, Th);
}

void autoFrameUnion(const std::vector<const FrameState*>& states, const std::vector<bool>& mirrored,
                    int size, float distance, NeuralCamera* cam, Vec3f* Th) {
  if (states.empty() || states.size() != mirrored.size()) fail("auto framing: no poses");
  FramingBounds b(distance);
  for (size_t i = 0; i < states.size(); ++i) b.add(*states[i], mirrored[i]);
  b.frame(size, cam, Th);
}

void FramingBounds::add(const FrameState& fs, bool mirrored) {
  const Vec3f Th(0, 0, distance);
  for (Eigen::Index v = 0; v < fs.posed.rows(); ++v) {
    Vec3f p = Vec3f(fs.posed.row(v)) + Th;
    if (mirrored) p.x() = -p.x();
    if (!(p.z() > 1e-3f))
      fail("auto framing: the hand reaches behind the camera; give a larger distance");
    x0 = std::min(x0, p.x() / p.z());
    x1 = std::max(x1, p.x() / p.z());
    y0 = std::min(y0, p.y() / p.z());
    y1 = std::max(y1, p.y() / p.z());
  }
  empty = false;
}

void FramingBounds::frame(int size, NeuralCamera* cam, Vec3f* Th) const {
  if (empty) fail("auto framing: no poses");
  *Th = Vec3f(0, 0, distance);
  const float side = std::max(x1 - x0, y1 - y0), f = float(size) / (1.3f * side);
  cam->K << f, 0, float(size) / 2 - f * 0.5f * (x0 + x1), 0, f,
      float(size) / 2 - f * 0.5f * (y0 + y1), 0, 0, 1;
  cam->R.setIdentity();
  cam->T.setZero();
  cam->width = cam->height = size;
}

namespace {

// Stage 0: everything a request controls, refused by name when unusable (after the callers' unit
// conversion, so a value finite in a request but not after scaling is caught here too).
void validate(const Avatar& a, const NeuralRenderParams& p) {
  const NeuralCamera& cam = p.cam;
  const int W = cam.width, H = cam.height;
  if (W < 1 || H < 1 || W > kMaxImageSide || H > kMaxImageSide)
    fail("render: image size ", W, "x", H, " outside 1..", kMaxImageSide);
  if (!cam.K.allFinite() || !(cam.K(0, 0) > 0) || !(cam.K(1, 1) > 0))
    fail("render: camera K must be finite with fx, fy > 0");
  const float maxT = kMaxTranslationM * a.cfg.scale;
  if (!cam.R.allFinite() ||
      (cam.R * cam.R.transpose() - Mat3f::Identity()).cwiseAbs().maxCoeff() > 1e-3f ||
      cam.R.determinant() < 0)
    fail("render: camera R is not a finite rotation matrix");
  for (int i = 0; i < 3; ++i) {
    if (!std::isfinite(cam.T[i]) || std::abs(cam.T[i]) > maxT)
      fail("render: camera translation[", i, "] is ", cam.T[i] / a.cfg.scale,
           " m, expected finite with |t| <= ", kMaxTranslationM, " m");
    if (!std::isfinite(p.Th[i]) || std::abs(p.Th[i]) > maxT)
      fail("render: hand translation[", i, "] is ", p.Th[i] / a.cfg.scale,
           " m, expected finite with |transl| <= ", kMaxTranslationM, " m");
    if (p.rayBox && (!std::isfinite(p.rayBox->first[i]) || !std::isfinite(p.rayBox->second[i]) ||
                     std::abs(p.rayBox->first[i]) > maxT || std::abs(p.rayBox->second[i]) > maxT))
      fail("render: ray_box[", i, "] must be finite within ", kMaxTranslationM, " m");
  }
  if (p.sampling == Sampling::Fast && (p.fastSamples < 2 || p.fastSamples > 1024))
    fail("render: fast samples ", p.fastSamples, " outside 2..1024");
  if (!(p.fastPixelTolerance >= -1 && p.fastPixelTolerance <= 1))
    fail("render: pixel tolerance ", p.fastPixelTolerance, " outside [0, 1] (-1 = the avatar's)");
  if (!(p.fastPixelDepth >= 0 && p.fastPixelDepth <= 1))
    fail("render: pixel depth tolerance ", p.fastPixelDepth, " m outside [0, 1]");
  if (p.fastPixelLevels < 0 || p.fastPixelLevels > 4)
    fail("render: pixel interpolation levels ", p.fastPixelLevels, " outside 0..4");
  if (!(p.edit.lightScale >= 0) || !std::isfinite(p.edit.lightScale))
    fail("render: light_scale ", p.edit.lightScale, " must be finite and >= 0");
}

// What every tile of one frame shares: the camera, the ray box, the sample grid, the shell,
// thresholds.
struct FrameSetup {
  const Avatar& a;
  const FrameState& fs;
  const NeuralRenderParams& p;
  int W = 0, H = 0, ns = 0;
  Vec3f boxMin, boxMax, origin;
  Mat3f Kinv;
  int tileSide = 0, tilesX = 0, tilesY = 0, nTiles = 0;
  // fast mode with calibrated margins (built once per pose)
  std::shared_ptr<const ProxyShell> shell;
  // ... and the coarse phase's guard (the proxy + 1 mm): a coarse ray evaluates every grid sample
  // within one sample spacing of it, so that a grazing chord through a finger thinner than the
  // coarse stride is never stepped over (fast mode with coarse-then-refine)
  std::shared_ptr<const ProxyShell> guard;
  float shadeEps = 0, termEps = 0;
  bool closeRays = false;
  // fast mode's dense-phase interpolation (1 = off; off with training records)
  int interpStride = 1;
  float mergeEps = 0,
        mergeBudget = 0;     // fast mode's shade merging (0 = off; off with training records)
  bool pixelInterp = false;  // fast mode's image-space interpolation (off with training records)
  int pixelTop = 1;          // its coarsest lattice step (a power of two; 1 = off)
  float pixelTolerance = 0;  // at step 1 (FrameSetup: given, or the avatar's calibrated one)
  // ... and pixels shaded at their neighbours' geometry (fastPixelShade)
  bool shadeGeometry = false;
  float boneMargin = 0;  // fast mode's bone margin, dm (0 = off; off with training records)
  FrameSetup(const Avatar& av, const FrameState& f, const NeuralRenderParams& pr)
      : a(av), fs(f), p(pr) {
    const AvatarConfig& cfg = a.cfg;
    W = p.cam.width;
    H = p.cam.height;
    // Ray box (reference mode): given, or the posed avatar mesh's AABB + offset, in the world
    // frame.
    if (p.rayBox) {
      boxMin = p.rayBox->first;
      boxMax = p.rayBox->second;
    } else {
      boxMin = fs.posed.colwise().minCoeff().transpose() - Vec3f::Constant(cfg.rayBoxOffset) + p.Th;
      boxMax = fs.posed.colwise().maxCoeff().transpose() + Vec3f::Constant(cfg.rayBoxOffset) + p.Th;
    }
    Kinv = p.cam.K.inverse();
    origin = -p.cam.R.transpose() * p.cam.T;
    ns = p.sampling == Sampling::Reference ? cfg.nRaySamples : p.fastSamples;
    // Small frames (live previews) get smaller tiles so that threads have work: at least 16 tiles,
    // of 8..p.tile pixels. The tiling depends on the image size only (never on the thread count:
    // same request, same bytes).
    tileSide = std::max(1, p.tile);
    while (tileSide > 8 && ((W + tileSide - 1) / tileSide) * ((H + tileSide - 1) / tileSide) < 16)
      tileSide /= 2;
    tilesX = (W + tileSide - 1) / tileSide;
    tilesY = (H + tileSide - 1) / tileSide;
    nTiles = tilesX * tilesY;
    shadeEps = p.sampling == Sampling::Fast ? p.fastShadeThreshold : p.shadeThreshold;
    termEps = p.sampling == Sampling::Fast ? p.fastTermination : 0.f;
    // a closed ray's last weight would differ from its record
    closeRays = p.fastClose && !p.samples;
    if (p.sampling == Sampling::Fast && p.useShell && cfg.shell.valid)
      shell = proxyShellScene(fs, cfg.shell);
    if (p.sampling == Sampling::Fast && p.coarseStride > 1) guard = coarseGuardScene(fs);
    pixelTolerance = p.fastPixelTolerance >= 0 ? p.fastPixelTolerance
                     : shell                   ? cfg.shell.pixelTolerance
                                               : 0.f;
    pixelInterp =
        p.sampling == Sampling::Fast && !p.samples && pixelTolerance > 0 && p.fastPixelLevels > 0;
    if (pixelInterp) pixelTop = 1 << std::min(p.fastPixelLevels, 4);
    shadeGeometry = pixelInterp && p.fastPixelShade;
    if (p.sampling == Sampling::Fast && !p.samples) {
      mergeEps = p.fastShadeMerge;
      mergeBudget = p.fastShadeMergeBudget;
    }
    if (p.sampling == Sampling::Fast && !p.samples) {
      interpStride = p.fastInterpStride > 0 ? p.fastInterpStride
                     : shell                ? std::max(1, cfg.shell.interpStride)
                                            : 1;
      boneMargin = p.fastBoneMargin >= 0 ? p.fastBoneMargin : shell ? cfg.shell.boneMargin : 0.f;
    }
  }
};

// What the tiles write per pixel.
struct FrameBuffers {
  std::vector<std::vector<Shaded>> tileShaded;
  // Image-space interpolation: per tile the rays not yet marched; per pixel the shaded sums the
  // decisions compare (7: sum w a s (3), w a (3), w s) and 1 where the pixel is interpolated.
  std::vector<std::vector<RayState>> waiting;
  std::vector<float> sums;
  std::vector<uint8_t> resolved, interpolated, hasRay;
  // the proxy seen through each pixel with a ray (hasRay; after the first pass)
  std::vector<ProxyHit> proxy;
  std::vector<float> chord;  // each ray's length inside the shell (its sample intervals)
  // shadeGeometry: each resolved pixel's weighted directed occupancy (16; NaN: none)
  std::vector<float> surfD;
  std::vector<std::vector<SampleRecord>> tileRecords;
  std::vector<float> alpha, depth, boneOcc;
  std::vector<uint8_t> mask;
  FrameBuffers(const FrameSetup& f)
      : tileShaded(size_t(f.nTiles)),
        tileRecords(f.p.samples ? size_t(f.nTiles) : 0),
        alpha(size_t(f.W) * f.H, 0.f),
        depth(size_t(f.W) * f.H,
              std::numeric_limits<float>::infinity()),  // background: Z = +inf (OpenEXR)
        boneOcc(f.p.perBoneOccupancy ? size_t(f.W) * f.H * 16 : 0, 0.f),
        mask(size_t(f.W) * f.H, 0) {
    if (f.pixelInterp) {
      const size_t np = size_t(f.W) * f.H;
      waiting.resize(size_t(f.nTiles));
      sums.assign(7 * np, 0.f);
      resolved.assign(np, 0);
      interpolated.assign(np, 0);
      hasRay.assign(np, 0);
      chord.assign(np, 0.f);
      if (f.shadeGeometry) surfD.assign(16 * np, std::numeric_limits<float>::quiet_NaN());
      proxy.resize(np);
    }
  }
};

// Stage 1: the tile's rays and their sample intervals. Rays outside every bound are background
// (mask set when they were inside the ray box: no network work).
void setupRays(const FrameSetup& f, int tile, std::vector<RayState>& rays,
               std::vector<uint8_t>& mask) {
  const NeuralRenderParams& p = f.p;
  const int tx = tile % f.tilesX, ty = tile / f.tilesX, ns = f.ns;
  for (int v = ty * f.tileSide; v < std::min(f.H, (ty + 1) * f.tileSide); ++v)
    for (int u = tx * f.tileSide; u < std::min(f.W, (tx + 1) * f.tileSide); ++u) {
      const Eigen::Vector3d dc = f.Kinv.cast<double>() * Eigen::Vector3d(u, v, 1.0);
      RayState r;
      r.pixel = v * f.W + u;
      r.o = f.origin;
      r.d = (p.cam.R.cast<double>().transpose() * dc).cast<float>();
      // Both modes place samples on the reference grid over the ray box; fast mode evaluates only
      // the grid points inside the union of the bone boxes (exact: occupancy and soft occupancy
      // are zero outside) and stops a ray once its transmittance is negligible.
      bool ok =
          referenceRayBox(f.boxMin, f.boxMax, f.a.cfg.rayBoxTestPad, r.o, &r.d, &r.near, &r.far);
      r.i1 = ns;
      if (ok && p.sampling == Sampling::Fast) {
        float b0, b1;
        ok = boneBoxInterval(f.fs, r.o - p.Th, r.d, &b0, &b1) && b1 >= r.near && b0 <= r.far;
        if (ok && f.shell) {
          r.nIv = f.shell->intervals(r.o - p.Th, r.d, std::max(b0, r.near), std::min(b1, r.far),
                                     r.iv0, r.iv1);
          ok = r.nIv > 0;
          if (ok) b0 = r.iv0[0], b1 = r.iv1[r.nIv - 1];
          if (!ok)
            // inside the ray box, outside the shell: background, no work
            mask[size_t(r.pixel)] = 1;
        }
        if (ok && f.guard)
          r.nPv = f.guard->intervals(r.o - p.Th, r.d, std::max(b0, r.near), std::min(b1, r.far),
                                     r.pv0, r.pv1);
        if (ok && r.far > r.near) {
          const float span = (r.far - r.near) / float(ns - 1);
          for (int k = 0; k < r.nPv; ++k) {
            r.pv0[k] -= span;
            r.pv1[k] += span;
          }
          r.i0 = std::max(0, int(std::floor((b0 - r.near) / span)) - 1);
          r.i1 = std::min(ns, int(std::ceil((b1 - r.near) / span)) + 2);
        }
      }
      if (!ok) continue;
      mask[size_t(r.pixel)] = 1;
      rays.push_back(r);
    }
  const bool coarseFirst = p.sampling == Sampling::Fast && p.coarseStride > 1;
  for (RayState& r : rays) {
    r.cur = r.i0;
    r.coarse = coarseFirst;
  }
}

// Stages 2-5 on one tile, round by round: the sample scheduler picks each active ray's next samples
// (ascending along each ray, so compositing and the directed occupancy's running maximum stay
// sequential), PairOF evaluates them, compositing folds them into their rays (coarse-then-refine
// triggers, termination, closing), and SELF shades the ones whose weight matters.
class TileMarch {
 public:
  TileMarch(const FrameSetup& f, ThreadScratch& S, std::vector<RayState>& rays,
            std::vector<Shaded>& out, std::vector<SampleRecord>* records)
      : f_(f),
        p_(f.p),
        S_(S),
        rays_(rays),
        out_(out),
        records_(records),
        wave_(f.p.sampling == Sampling::Fast ? kWaveFast : kWave),
        stride_(std::max(1, f.p.coarseStride)),
        interp_(f.interpStride),
        recoarsen_(f.p.sampling == Sampling::Fast && stride_ > 1 && interp_ <= 1
                       ? std::max(0, f.p.fastRecoarsen)
                       : 0) {}

  // SELF runs on the shading requests of several rounds at once (at least kShadeBatch, and the rest
  // at the end): a round composites a few samples per ray, and a product over a handful of rows
  // streams all of SELF's weights (about 0.9 MB in bf16) for them. Nothing in the march reads the
  // shaded colours, and every kernel path computes a row independently of the rows beside it.
  void run() {
    S_.shadeX.clear();
    S_.shadeD.clear();
    for (;;) {
      auto t0 = Clock::now();
      const bool pending = schedule();
      const int n = int(S_.sampleRay.size());
      if (n == 0 && !pending) break;
      occupancy(n, t0);
      t0 = Clock::now();
      composite(n);
      S_.st.composite.ms += msSince(t0);
      if (S_.shadeX.size() / 3 >= size_t(kShadeBatch)) {
        t0 = Clock::now();
        shade();
        S_.st.shading.ms += msSince(t0);
      }
    }
    const auto t0 = Clock::now();
    shade();
    S_.st.shading.ms += msSince(t0);
  }

 private:
  float sampleT(const RayState& r, int i) const {
    const float s = linspace01(i, f_.ns);
    return r.near * (1.f - s) + r.far * s;
  }
  void take(int ri, int i, float t) {
    const RayState& r = rays_[size_t(ri)];
    const Vec3f x = r.o + t * r.d - p_.Th;
    S_.x.insert(S_.x.end(), {x.x(), x.y(), x.z()});
    S_.sampleRay.push_back(ri);
    S_.sampleIdx.push_back(i);
    S_.sampleT.push_back(t);
  }

  // The sample scheduler: each active ray's back-fill, then its next `wave` wanted samples (every
  // stride-th while coarse). Returns whether a ray has a stashed trigger sample still to composite.
  bool schedule() {
    S_.x.clear();
    S_.sampleRay.clear();
    S_.sampleIdx.clear();
    S_.sampleT.clear();
    bool pending = false;
    for (size_t ri = 0; ri < rays_.size(); ++ri) {
      RayState& r = rays_[ri];
      if (r.done) continue;
      pending |= r.stash;
      for (int i = r.backFrom; i < r.backTo; ++i) {
        const float t = sampleT(r, i);
        if (r.wants(t)) take(int(ri), i, t);
      }
      r.backFrom = r.backTo;
      for (int taken = 0; r.cur < r.i1 && taken < wave_;) {
        if (interp_ > 1 && !r.coarse && !r.stash && r.lastIdx == r.cur - 1 &&
            r.cur + interp_ - 1 < r.i1) {
          // Dense phase with interpolation: the next anchor, if every sample up to it is wanted.
          const int a = r.cur + interp_ - 1;
          bool all = true;
          for (int i = r.cur; i <= a && all; ++i) all = r.wants(sampleT(r, i));
          if (all) {
            take(int(ri), a, sampleT(r, a));
            r.anchorIdx = a;
            r.cur = a + 1;
            ++taken;
            continue;
          }
        }
        const int i = r.cur++;
        const float t = sampleT(r, i);
        if (!r.wants(t)) continue;
        if (r.coarse && (r.wantedSeen++ % stride_) != 0 && !r.nearGuard(t)) continue;
        take(int(ri), i, t);
        ++taken;
      }
    }
    return pending;
  }

  // PairOF on this round's samples.
  void occupancy(int n, Clock::time_point t0) {
    S_.occ.resize(size_t(n));
    S_.soft.resize(size_t(n) * 16);
    kern::PairOFStats ps;
    for (int b = 0; b < n; b += kMaxBatch) {
      const int m = std::min(kMaxBatch, n - b);
      kern::pairofBatch(f_.a.pairof, f_.fs.pairof, &S_.x[size_t(3 * b)], m, &S_.occ[size_t(b)],
                        &S_.soft[size_t(16 * b)], nullptr, S_.pof, &ps, f_.boneMargin);
    }
    S_.st.pairof.ms += msSince(t0);
    S_.st.pairof.samples += n;
    S_.st.pairof.macs += ps.macs;
    S_.st.samples += n;
    S_.st.inBox += ps.inBox;
    S_.st.pairEvals += ps.pairEvals;
  }

  // One sample into its ray: weights, the samples to shade (ray order, then sample order),
  // termination. carry: colour weight of interpolated samples before this one (their alpha is
  // composited already).
  void compose(RayState& r, float alpha, const float* soft, const float* x, float t, int idx,
               float carry = 0.f) {
    const float w = kern::compositeSample(r.acc, alpha, soft, t);
    r.lastIdx = idx;
    r.lastAlpha = alpha;
    std::copy(soft, soft + 16, r.lastSoft);
    r.lastEntry = -1;
    if (f_.mergeEps > 0 && r.lastShaded >= 0 && w + carry < f_.mergeEps &&
        r.mergedW + w + carry <= f_.mergeBudget) {
      // Shade merging: a small weight goes to the ray's previous shaded sample.
      r.mergedW += w + carry;
      out_[size_t(r.lastShaded)].w += w + carry;
    } else if (w + carry > f_.shadeEps) {
      S_.shadeX.insert(S_.shadeX.end(), x, x + 3);
      for (int k = 0; k < 16; ++k) {
        const float d = ((p_.edit.shadowMask >> k) & 1) ? 0.f : r.acc.D[k];
        S_.shadeD.push_back(d);
        r.dSum[k] += (w + carry) * d;
      }
      r.dW += w + carry;
      r.lastShaded = r.lastEntry = int(out_.size());
      out_.push_back({r.pixel, w + carry, t, 0.f, {0, 0, 0}});
    }
    terminate(r);
  }
  void terminate(RayState& r) {
    if (f_.termEps > 0 && r.acc.T < f_.termEps) {
      r.done = true;
      // Closed: the transmittance left would be absorbed just behind, by the surface the ray is in;
      // the ray's last shaded sample takes it (alpha -> 1 as in the reference, colour and depth of
      // that surface), instead of losing it.
      if (f_.closeRays && r.lastShaded >= 0) {
        Shaded& last = out_[size_t(r.lastShaded)];
        last.w += r.acc.T;
        r.acc.A += r.acc.T;
        r.acc.wt += r.acc.T * last.t;
        r.acc.T = 0;
      }
    }
  }
  void flush(RayState& r) {
    r.stash = false;
    if (!r.done) compose(r, r.stashAlpha, r.stashSoft, r.stashX, r.stashT, r.stashIdx);
  }

  // An anchor of the interpolated dense phase. Where alpha changes by at most fastInterpAlpha
  // between the last sample and the anchor, the samples between are composited with linearly
  // interpolated alpha and soft occupancies, and their colour weight goes to the two samples'
  // shading (split linearly; all to the anchor when the last sample was not shaded). The directed
  // occupancy at the anchor - the running maximum - is what full evaluation gives unless a soft
  // occupancy peaks between the two (a linear interpolant never exceeds its ends). Otherwise the
  // samples between are evaluated first (the back-fill) and the anchor waits in the stash.
  void anchor(RayState& r, int idx, float alpha, const float* so, const float* xj, float t) {
    r.anchorIdx = -1;
    if (std::abs(alpha - r.lastAlpha) > p_.fastInterpAlpha) {
      stashForBackFill(r, idx, alpha, so, xj, t, r.lastIdx + 1);
      return;
    }
    // (compose() below is the first to overwrite r.last*.)
    const int l = r.lastIdx, e0 = r.lastEntry;
    const float a0 = r.lastAlpha;
    const float* s0 = r.lastSoft;
    float sm[16], carry = 0;
    for (int m = l + 1; m < idx; ++m) {
      const float lam = float(m - l) / float(idx - l);
      for (int k = 0; k < 16; ++k) sm[k] = s0[k] + lam * (so[k] - s0[k]);
      const float w = kern::compositeSample(r.acc, a0 + lam * (alpha - a0), sm, sampleT(r, m));
      if (e0 >= 0) {
        out_[size_t(e0)].w += (1.f - lam) * w;
        carry += lam * w;
      } else {
        carry += w;
      }
      if (f_.termEps > 0 && r.acc.T < f_.termEps) {
        // Ends between the two: the anchor's share to the last shading, then the usual closing.
        if (r.lastShaded >= 0) out_[size_t(r.lastShaded)].w += carry;
        terminate(r);
        return;
      }
    }
    compose(r, alpha, so, xj, t, idx, carry);
  }

  // A sample that waits (the stash) until the ray's skipped samples from backFrom up to it have
  // been evaluated next round (the back-fill): the coarse phase's trigger, or an anchor whose
  // interval the field changes too much in. Later samples of this round for the ray are discarded.
  void stashForBackFill(RayState& r, int idx, float alpha, const float* so, const float* xj,
                        float t, int backFrom) {
    r.triggered = r.stash = true;
    r.quiet = 0;
    r.stashIdx = idx;
    r.stashAlpha = alpha;
    r.stashT = t;
    std::copy(xj, xj + 3, r.stashX);
    std::copy(so, so + 16, r.stashSoft);
    r.backFrom = backFrom;
    r.backTo = idx;
    r.cur = idx + 1;
  }

  // Compositing in ray order, then sample order; a coarse sample above the trigger is stashed and
  // the ray's skipped samples before it are scheduled (the back-fill) for the next round.
  void composite(int n) {
    for (int j = 0; j < n; ++j) {
      RayState& r = rays_[size_t(S_.sampleRay[size_t(j)])];
      if (r.done || r.triggered) continue;
      const int idx = S_.sampleIdx[size_t(j)];
      if (r.stash && idx > r.stashIdx)
        flush(r);  // the back-fill is in: the trigger sample, then the rest
      if (r.done) continue;
      const float alpha = S_.occ[size_t(j)];
      const float* so = &S_.soft[size_t(16 * j)];
      const float* xj = &S_.x[size_t(3 * j)];
      if (idx == r.anchorIdx) {
        anchor(r, idx, alpha, so, xj, S_.sampleT[size_t(j)]);
        continue;
      }
      if (r.coarse) {
        if (alpha > p_.coarseTrigger) {
          r.coarse = false;
          // (the coarse samples taken beyond it this round are discarded)
          stashForBackFill(r, idx, alpha, so, xj, S_.sampleT[size_t(j)],
                           r.lastCoarse >= 0 ? r.lastCoarse + 1 : r.i0);
          continue;
        }
        r.lastCoarse = idx;
      }
      const bool dense = !r.coarse;
      compose(r, alpha, so, xj, S_.sampleT[size_t(j)], idx);
      if (dense && recoarsen_ > 0 && !r.done && !r.stash) {
        // Out of the field again (past a finger, or into the gap before the next part): coarse
        // until the next trigger, whose back-fill starts after this sample.
        r.quiet = alpha <= p_.coarseTrigger ? r.quiet + 1 : 0;
        if (r.quiet >= recoarsen_) {
          r.coarse = true;
          r.quiet = 0;
          r.wantedSeen = 1;  // the next coarse sample is stride - 1 wanted samples on
          r.lastCoarse = idx;
        }
      }
    }
    for (RayState& r : rays_) {
      if (r.stash && !r.triggered) flush(r);  // nothing after the back-fill this round
      r.triggered = false;
    }
  }

  // SELF on the samples composited this round with weight above the threshold (and their training
  // records when asked for).
  void shade() {
    const int m = int(S_.shadeX.size() / 3);
    if (m == 0) return;
    // the requests are the last m entries, in order
    Shaded* dst = out_.data() + (out_.size() - size_t(m));
    shadeScratch(f_.a, f_.fs, S_, m, dst);
    if (records_)
      for (int i = 0; i < m; ++i) {
        SampleRecord r{};
        r.pixel = dst[i].pixel;
        r.w = dst[i].w;
        r.t = dst[i].t;
        std::memcpy(r.x, &S_.shadeX[size_t(3 * i)], sizeof r.x);
        std::memcpy(r.D, &S_.shadeD[size_t(16 * i)], sizeof r.D);
        float d2[4];
        f_.fs.grid.query4(r.x, r.knn, d2);
        kern::idwWeights(d2, r.idw);  // (what SELF blended them with)
        records_->push_back(r);
      }
    S_.shadeX.clear();
    S_.shadeD.clear();
  }

  const FrameSetup& f_;
  const NeuralRenderParams& p_;
  ThreadScratch& S_;
  std::vector<RayState>& rays_;
  std::vector<Shaded>& out_;
  std::vector<SampleRecord>* records_;
  const int wave_, stride_, interp_;
  const int recoarsen_;  // fast mode: quiet dense samples in a row before a ray is coarse again (0
                         // = never)
};

// A marched ray's pixel outputs.
void writeRays(const FrameSetup& f, const std::vector<RayState>& rays, FrameBuffers& buf) {
  for (const RayState& r : rays) {
    buf.alpha[size_t(r.pixel)] = r.acc.A;
    buf.depth[size_t(r.pixel)] =
        r.acc.A > 0 ? r.acc.wt / r.acc.A / f.a.cfg.scale : std::numeric_limits<float>::infinity();
    if (f.p.perBoneOccupancy)
      for (int k = 0; k < 16; ++k) buf.boneOcc[size_t(r.pixel) * 16 + size_t(k)] = r.acc.D[k];
    if (f.shadeGeometry && r.dW > 0)
      for (int k = 0; k < 16; ++k) buf.surfD[16 * size_t(r.pixel) + size_t(k)] = r.dSum[k] / r.dW;
  }
}

// Image-space interpolation. A pixel's step is the largest power of two (at most
// FrameSetup::pixelTop) dividing both its coordinates; the pixels of the top step (the lattice) are
// marched first, then each finer step's pixels between them, each from 2 (same row or column) or 4
// (diagonal) neighbours one step away - already marched or interpolated - or marched itself where
// they disagree.
int pixelStep(const FrameSetup& f, int pixel) {
  const int u = pixel % f.W, v = pixel / f.W;
  int h = f.pixelTop;
  while (h > 1 && ((u | v) & (h - 1))) h >>= 1;
  return h;
}

// The tile's rays of this step stay in rays; the finer ones wait.
void takeStep(const FrameSetup& f, int step, std::vector<RayState>& rays,
              std::vector<RayState>& waiting) {
  size_t n = 0;
  for (RayState& r : rays)
    if (pixelStep(f, r.pixel) >= step)
      rays[n++] = r;
    else
      waiting.push_back(r);
  rays.resize(n);
}

// A marched ray's shaded sums (the decisions' inputs; the film sums its samples itself).
void sumShaded(const std::vector<Shaded>& out, size_t from, FrameBuffers& buf) {
  for (size_t i = from; i < out.size(); ++i) {
    const Shaded& x = out[i];
    float* s = &buf.sums[7 * size_t(x.pixel)];
    for (int c = 0; c < 3; ++c) {
      s[c] += x.w * (x.a[c] * x.s);
      s[3 + c] += x.w * x.a[c];
    }
    s[6] += x.w * x.s;
  }
}

// The neighbours a pixel of `step` is interpolated from (outside the image: none, returns 0).
int pixelNeighbours(const FrameSetup& f, int pixel, int step, int nb[4]) {
  const int u = pixel % f.W, v = pixel / f.W;
  const bool ou = (u / step) & 1, ov = (v / step) & 1;
  int k = 0;
  auto add = [&](int x, int y) {
    if (x < 0 || y < 0 || x >= f.W || y >= f.H) return false;
    nb[k++] = y * f.W + x;
    return true;
  };
  bool ok;
  if (ou && ov)
    ok = add(u - step, v - step) && add(u + step, v - step) && add(u - step, v + step) &&
         add(u + step, v + step);
  else if (ou)
    ok = add(u - step, v) && add(u + step, v);
  else
    ok = add(u, v - step) && add(u, v + step);
  return ok ? k : 0;
}

// Whether two proxy regions (traceProxy: dominant bone, 16 = wrist cap, -1 = missed) are one
// continuous surface: the same bone, a bone and its parent or child, or the wrist cap and the
// wrist. Two fingers (siblings) are not.
bool regionsTouch(const Avatar& a, int r, int q) {
  if (r < 0 || q < 0) return false;
  if (r == q) return true;
  if (r == 16 || q == 16) return std::min(r, q) == 0;
  return a.hd.parents[size_t(r)] == q || a.hd.parents[size_t(q)] == r;
}

// A pixel shaded at its neighbours' geometry (interpolateStep): its point on its own ray (its proxy
// hit moved by their mean field-to-proxy offset), their mean alpha as the sample's weight and their
// mean directed occupancy.
struct GeometryPixel {
  int pixel;
  float w, t, x[3], D[16];
};

// One step's waiting rays of a tile: interpolated where their neighbours all hit and agree within
// fastPixelTolerance (alpha, premultiplied colour, albedo, illumination) and fastPixelDepth (depth,
// proxy, chord); where only the colours disagree and fastPixelShade is on, the pixel takes the
// neighbours' geometry and goes into *shade (SELF at its own surface point, no PairOF); the rest go
// into *march. Returns the pixels interpolated.
int64_t interpolateStep(const FrameSetup& f, int step, std::vector<RayState>& waiting,
                        FrameBuffers& buf, std::vector<RayState>* march,
                        std::vector<GeometryPixel>* shade) {
  const float tol = f.pixelTolerance / float(step), dtol = f.p.fastPixelDepth;
  int64_t n = 0;
  size_t keep = 0;
  for (RayState& r : waiting) {
    if (pixelStep(f, r.pixel) != step) {
      waiting[keep++] = r;
      continue;
    }
    int nb[4];
    const int k = pixelNeighbours(f, r.pixel, step, nb);
    bool ok = k > 0;
    for (int j = 0; j < k && ok; ++j)
      ok = buf.resolved[size_t(nb[j])] && buf.alpha[size_t(nb[j])] > 0;
    // Background: every neighbour outside the shell or marched to (almost) nothing, the proxy
    // missed here too, and the same chord guard as below (a grazing chord through the field's
    // fringe).
    bool bg = k > 0 && f.p.fastPixelBackground >= 0;
    for (int j = 0; j < k && bg; ++j) {
      const size_t q = size_t(nb[j]);
      bg = !buf.hasRay[q] || (buf.resolved[q] && buf.alpha[q] <= f.p.fastPixelBackground);
    }
    if (bg) {
      ok = false;
      bg = std::isinf(buf.proxy[size_t(r.pixel)].t);
      float cMean = 0;
      for (int j = 0; j < k; ++j) cMean += buf.chord[size_t(nb[j])] / float(k);
      bg = bg && std::abs(buf.chord[size_t(r.pixel)] - cMean) <= dtol * f.a.cfg.scale;
    }
    bool colours = ok;  // the colour tests (ok: the geometric ones)
    float tShade = 0;   // where the pixel is shaded at its neighbours' geometry: its ray parameter
    if (ok) {
      float lo[9], hi[9];
      for (int j = 0; j < k; ++j) {
        const size_t q = size_t(nb[j]);
        float val[9];
        std::copy(&buf.sums[7 * q], &buf.sums[7 * q] + 7, val);
        val[7] = buf.alpha[q];
        val[8] = buf.depth[q];
        for (int c = 0; c < 9; ++c) {
          lo[c] = j ? std::min(lo[c], val[c]) : val[c];
          hi[c] = j ? std::max(hi[c], val[c]) : val[c];
        }
      }
      for (int c = 0; c < 7 && colours; ++c) colours = hi[c] - lo[c] <= tol;
      ok = hi[7] - lo[7] <= tol;
      // The proxy through this pixel where its neighbours' proxy depths put it (a gap between
      // fingers, a fingertip or a fold narrower than the step shows here, not in the neighbours'
      // colours). Where none of them sees the proxy (the field's fringe around it), this pixel must
      // not either.
      float tMean = 0;
      for (int j = 0; j < k; ++j) tMean += buf.proxy[size_t(nb[j])].t / float(k);
      const float tp = buf.proxy[size_t(r.pixel)].t;
      bool miss = true;
      for (int j = 0; j < k; ++j) miss = miss && std::isinf(buf.proxy[size_t(nb[j])].t);
      ok = ok && (miss ? std::isinf(tp)
                       : std::isfinite(tMean) && std::abs(tp - tMean) <= dtol * f.a.cfg.scale);
      // And its ray's length inside the shell (a grazing chord through the field's fringe).
      float cMean = 0;
      for (int j = 0; j < k; ++j) cMean += buf.chord[size_t(nb[j])] / float(k);
      ok = ok && std::abs(buf.chord[size_t(r.pixel)] - cMean) <= dtol * f.a.cfg.scale;
      if (ok && colours) {
        ok = hi[8] - lo[8] <= dtol;  // interpolated: the neighbours' depths agree
      } else if (ok) {
        // Shaded at the neighbours' geometry: each neighbour's field depth sits at the same offset
        // from the proxy it sees (within fastPixelShadeOffset; a slanted surface may differ in
        // depth, not in offset), and this pixel's point is its own proxy hit at their mean offset.
        // It needs their directed occupancy (a neighbour whose weight all went below the shading
        // threshold has none).
        ok = f.shadeGeometry && std::isfinite(tp) && !miss;
        float oLo = 0, oHi = 0, oMean = 0;
        for (int j = 0; j < k && ok; ++j) {
          const size_t q = size_t(nb[j]);
          const float o = buf.depth[q] * f.a.cfg.scale - buf.proxy[q].t;
          ok = std::isfinite(o) && !std::isnan(buf.surfD[16 * q]);
          oLo = j ? std::min(oLo, o) : o;
          oHi = j ? std::max(oHi, o) : o;
          oMean += o / float(k);
        }
        ok = ok && oHi - oLo <= f.p.fastPixelShadeOffset * f.a.cfg.scale;
        // And the proxy it sees belongs to the same bone as each neighbour's, or to its parent or
        // child: where two fingers' proxies touch, the field may leave a gap narrower than the step
        // that none of the other tests sees (the default avatar: alpha 0.33 between two
        // neighbours' 1.0).
        const int rp = buf.proxy[size_t(r.pixel)].region;
        for (int j = 0; j < k && ok; ++j)
          ok = regionsTouch(f.a, rp, buf.proxy[size_t(nb[j])].region);
        tShade = tp + oMean;
      }
    }
    if (!ok && !bg) {
      march->push_back(r);
      continue;
    }
    const size_t px = size_t(r.pixel);
    const float share = 1.f / float(k);
    float A = 0, wt = 0;
    for (int j = 0; j < k; ++j) {
      const size_t q = size_t(nb[j]);
      if (colours || bg)
        for (int c = 0; c < 7; ++c)
          buf.sums[7 * px + size_t(c)] += share * buf.sums[7 * q + size_t(c)];
      A += share * buf.alpha[q];
      if (buf.alpha[q] > 0) wt += share * buf.alpha[q] * buf.depth[q];
      if (f.p.perBoneOccupancy)
        for (int b = 0; b < 16; ++b)
          buf.boneOcc[px * 16 + size_t(b)] += share * buf.boneOcc[q * 16 + size_t(b)];
    }
    buf.alpha[px] = A;
    buf.depth[px] = A > 0 ? wt / A : std::numeric_limits<float>::infinity();
    buf.resolved[px] = 1;
    // The directed occupancy (NaN when a neighbour has none): the mean of the neighbours'.
    for (int c = 0; c < 16 && f.shadeGeometry; ++c) {
      float d = 0;
      for (int j = 0; j < k; ++j) d += share * buf.surfD[16 * size_t(nb[j]) + size_t(c)];
      buf.surfD[16 * px + size_t(c)] = d;
    }
    if (colours || bg) {
      ++n;
      buf.interpolated[px] = 1;
      continue;
    }
    GeometryPixel g;
    g.pixel = r.pixel;
    g.w = A;
    g.t = tShade;
    buf.depth[px] = tShade / f.a.cfg.scale;
    const Vec3f x = r.o + g.t * r.d - f.p.Th;
    std::copy(x.data(), x.data() + 3, g.x);
    std::copy(&buf.surfD[16 * px], &buf.surfD[16 * px] + 16, g.D);
    buf.interpolated[px] = 2;
    shade->push_back(g);
  }
  waiting.resize(keep);
  return n;
}

// SELF on the pixels shaded at their neighbours' geometry, one sample each, into the tile's list.
void shadeGeometryPixels(const FrameSetup& f, ThreadScratch& S,
                         const std::vector<GeometryPixel>& px, std::vector<Shaded>& out) {
  const int m = int(px.size());
  if (m == 0) return;
  const auto t0 = Clock::now();
  S.shadeX.resize(size_t(3 * m));
  S.shadeD.resize(size_t(16 * m));
  for (int i = 0; i < m; ++i) {
    std::copy(px[size_t(i)].x, px[size_t(i)].x + 3, &S.shadeX[size_t(3 * i)]);
    std::copy(px[size_t(i)].D, px[size_t(i)].D + 16, &S.shadeD[size_t(16 * i)]);
  }
  const size_t from = out.size();
  for (const GeometryPixel& g : px) out.push_back({g.pixel, g.w, g.t, 0.f, {0, 0, 0}});
  shadeScratch(f.a, f.fs, S, m, out.data() + from);
  S.st.shading.ms += msSince(t0);
  S.st.geometryShadedPixels += m;
}

// The film's last step for interpolated pixels: each is the mean of its neighbours' final values,
// coarse steps first (their neighbours are final by then).
void developInterpolated(const FrameSetup& f, const FrameBuffers& b, NeuralFrame& fr) {
  for (int step = f.pixelTop / 2; step >= 1; step /= 2)
    for (int px = 0; px < f.W * f.H; ++px) {
      if (b.interpolated[size_t(px)] != 1 || pixelStep(f, px) != step) continue;
      int nb[4];
      const int k = pixelNeighbours(f, px, step, nb);
      const float share = 1.f / float(k);
      float rgb[3] = {}, alb[3] = {}, ill = 0;
      for (int j = 0; j < k; ++j) {
        const size_t q = size_t(nb[j]);
        for (int c = 0; c < 3; ++c) {
          rgb[c] += share * fr.rgb[3 * q + size_t(c)];
          alb[c] += share * fr.albedo[3 * q + size_t(c)];
        }
        ill += share * fr.illum[q];
      }
      for (int c = 0; c < 3; ++c) {
        fr.rgb[3 * size_t(px) + size_t(c)] = rgb[c];
        fr.albedo[3 * size_t(px) + size_t(c)] = alb[c];
      }
      fr.illum[size_t(px)] = ill;
    }
}

// Stage 6, the film: the albedo edit's shift, the per-pixel sums of the shaded samples (light scale
// on the sums, so the illumination layer and the foreground colour scale by exactly lambda), the
// background, the proxy normals and the EXR layers.
void developFilm(const FrameSetup& f, FrameBuffers& b, NeuralFrame& fr) {
  const NeuralRenderParams& p = f.p;
  NeuralRenderStats& st = fr.stats;
  auto t0 = Clock::now();
  // over the marched pixels (the interpolated ones have no shaded samples of their own)
  double sumA = 0;
  for (size_t i = 0; i < b.alpha.size(); ++i)
    if (!f.pixelInterp || !b.interpolated[i]) sumA += b.alpha[i];
  auto meanAlbedo = [&](const Vec3f& delta, bool clamp) {
    Eigen::Vector3d s = Eigen::Vector3d::Zero();
    for (auto& ts : b.tileShaded)
      for (const Shaded& x : ts)
        for (int c = 0; c < 3; ++c) {
          float v = x.a[c] + delta[c];
          if (clamp) v = std::clamp(v, 0.f, 1.f);
          s[c] += double(x.w) * v;
        }
    return sumA > 0 ? Vec3f((s / sumA).cast<float>()) : Vec3f::Zero();
  };
  st.albedoMean = meanAlbedo(Vec3f::Zero(), false);
  Vec3f delta = p.edit.albedoShift ? *p.edit.albedoShift : Vec3f::Zero();
  if (p.edit.albedoTargetMean) {
    delta = *p.edit.albedoTargetMean - st.albedoMean;
    if (p.edit
            .albedoClamp)  // the clamp makes the mean non-linear in delta: a few fixed-point steps
      for (int it = 0; it < 20; ++it) delta += *p.edit.albedoTargetMean - meanAlbedo(delta, true);
  }
  st.albedoDelta = delta;
  const size_t np = size_t(f.W) * f.H;
  fr.rgb.assign(3 * np, 0.f);
  fr.albedo.assign(3 * np, 0.f);
  fr.illum.assign(np, 0.f);
  fr.alpha = b.alpha;
  fr.rayMask = b.mask;
  fr.interpolated = b.interpolated;
  const float lam = p.edit.lightScale;
  for (auto& ts : b.tileShaded)
    for (const Shaded& x : ts) {
      const size_t px = size_t(x.pixel);
      for (int c = 0; c < 3; ++c) {
        float av = x.a[c] + delta[c];
        if (p.edit.albedoClamp) av = std::clamp(av, 0.f, 1.f);
        fr.rgb[3 * px + size_t(c)] += x.w * (av * x.s);
        fr.albedo[3 * px + size_t(c)] += x.w * av;
      }
      fr.illum[px] += x.w * x.s;
    }
  for (size_t i = 0; i < np; ++i) {
    fr.illum[i] *= lam;
    for (int c = 0; c < 3; ++c) {
      fr.rgb[3 * i + size_t(c)] =
          lam * fr.rgb[3 * i + size_t(c)] + (1.f - b.alpha[i]) * p.background[c];
      fr.albedo[3 * i + size_t(c)] += (1.f - b.alpha[i]) * p.background[c];
    }
  }
  if (f.pixelInterp) developInterpolated(f, b, fr);
  st.composite.ms += msSince(t0);
  // Normals from the proxy (the sealed posed MANO-HD mesh), then the film.
  t0 = Clock::now();
  const std::vector<float> nrm = proxyNormals(f.fs, p.cam, p.Th, b.alpha, b.proxy, b.hasRay);
  st.composite.ms += msSince(t0);
  writeFilm(fr, b.depth, nrm, p.perBoneOccupancy ? &b.boneOcc : nullptr, p.cam, f.a.cfg.scale,
            p.background);
  Image& img = fr.image;
  // What ran, in the formats a request takes (docs/formats.md): local renders, the server and batch
  // jobs write the same header.
  img.attributes["avatar"] = f.a.cfg.name;
  img.attributes["seed"] =
      f.fs.injected ? "injected part samples" : std::to_string(f.fs.input.seed);
  const Vec3f transl =
      (p.Th + (p.translOrigin == TranslOrigin::Mano ? f.fs.manoOrigin : Vec3f::Zero())) /
      f.a.cfg.scale;
  img.attributes["pose"] = poseJson(f.fs.input, transl, p.translOrigin).dump();
  {
    const RenderEdit& e = p.edit;
    nlohmann::json edit = {{"light_scale", e.lightScale}, {"albedo_clamp", e.albedoClamp}};
    if (e.albedoShift)
      edit["albedo_shift"] = {e.albedoShift->x(), e.albedoShift->y(), e.albedoShift->z()};
    if (e.albedoTargetMean)
      edit["albedo_target"] = {e.albedoTargetMean->x(), e.albedoTargetMean->y(),
                               e.albedoTargetMean->z()};
    std::vector<int> bones;
    for (int k = 0; k < 16; ++k)
      if ((e.shadowMask >> k) & 1) bones.push_back(k);
    edit["shadow_bones"] = bones;
    img.attributes["edit"] = edit.dump();
  }
  img.attributes["gemm"] = st.gemm;  // precision and ISA that ran (reproducible per this pair)
  img.attributes["frame_precision"] = kern::precisionName(f.fs.input.precision);
  img.attributes["sampling"] =
      p.sampling != Sampling::Fast ? "reference"
      : !f.shell
          ? "fast (bone-box intervals)"
          : "fast (calibrated proxy shell, interpolation stride " + std::to_string(f.interpStride) +
                ", pixel tolerance " +
                (f.pixelInterp ? formatG(f.pixelTolerance) : std::string("off")) +
                ", bone margin " +
                (f.boneMargin > 0 ? formatG(100 * f.boneMargin) + " mm" : std::string("off")) + ")";
}

}  // namespace

NeuralFrame renderNeural(const Avatar& a, const FrameState& fs, const NeuralRenderParams& p) {
  const auto tStart = Clock::now();
  validate(a, p);
  // The sealed proxy's scene (normals, at the end) is built beside the shell's (FrameSetup, needed
  // first) and the march; both are kept in fs.scenes for the pose's next render.
  tbb::task_group sceneBuild;
  sceneBuild.run([&] {
    try {
      sealedProxyScene(fs);
    } catch (...) {  // the film builds it again and reports the error there
    }
  });
  struct Join {
    tbb::task_group& g;
    ~Join() { g.wait(); }  // also on the error paths: the task refers to fs
  } join{sceneBuild};
  const FrameSetup f(a, fs, p);
  FrameBuffers buf(f);
  const double tSetup = msSince(tStart);
  tbb::enumerable_thread_specific<ThreadScratch> scratch;
  std::atomic<bool> cancelled{false};
  std::mutex progressMu;
  int tilesDone = 0;
  int levels = 1;
  for (int h = f.pixelTop; h > 1; h /= 2) ++levels;
  const int totalSteps = levels * f.nTiles;
  const kern::GemmConfig gemmCfg = resolveGemm(a, p.sampling, p.precision);
  // Polled between tiles: the caller's cancellation, once seen, holds for every later tile and
  // pass.
  auto stop = [&] {
    if (cancelled.load(std::memory_order_relaxed)) return true;
    if (p.cancelled && p.cancelled()) cancelled = true;
    return cancelled.load(std::memory_order_relaxed);
  };
  // One tile's rays of one pass: marched, their pixels written; with image-space interpolation also
  // their sums and that they are resolved (what the next pass's decisions read). Then the progress.
  auto march = [&](ThreadScratch& S, int tile, std::vector<RayState>& rays,
                   std::vector<SampleRecord>* records) {
    std::vector<Shaded>& out = buf.tileShaded[size_t(tile)];
    const size_t from = out.size();
    TileMarch(f, S, rays, out, records).run();
    writeRays(f, rays, buf);
    if (f.pixelInterp) {
      sumShaded(out, from, buf);
      for (const RayState& r : rays) buf.resolved[size_t(r.pixel)] = 1;
    }
    if (p.progress) {
      const std::lock_guard<std::mutex> lock(progressMu);
      p.progress(++tilesDone, totalSteps);
    }
  };
  tbb::parallel_for(tbb::blocked_range<int>(0, f.nTiles, 1),
                    [&](const tbb::blocked_range<int>& range) {
                      ThreadScratch& S = scratch.local();
                      const kern::GemmScope gemmScope(gemmCfg);
                      for (int tile = range.begin(); tile < range.end(); ++tile) {
                        if (stop()) return;
                        auto t0 = Clock::now();
                        std::vector<RayState> rays;
                        setupRays(f, tile, rays, buf.mask);
                        S.st.rays.ms += msSince(t0);
                        S.st.validRays += int64_t(rays.size());
                        if (f.pixelInterp) {
                          for (const RayState& r : rays) {
                            buf.hasRay[size_t(r.pixel)] = 1;
                            float len = 0;
                            for (int k = 0; k < r.nIv; ++k) len += r.iv1[k] - r.iv0[k];
                            buf.chord[size_t(r.pixel)] = len;
                          }
                          takeStep(f, f.pixelTop, rays, buf.waiting[size_t(tile)]);
                        }
                        march(S, tile, rays, p.samples ? &buf.tileRecords[size_t(tile)] : nullptr);
                      }
                    });
  const double tPass0 = msSince(tStart);
  if (f.pixelInterp && !stop()) {
    sceneBuild.wait();
    const std::shared_ptr<const EmbreeMesh> mesh = sealedProxyScene(fs);
    const RTCScene scene = mesh->scene();
    tbb::parallel_for(tbb::blocked_range<size_t>(0, buf.hasRay.size(), 1024),
                      [&](const tbb::blocked_range<size_t>& r) {
                        for (size_t i = r.begin(); i < r.end(); ++i)
                          if (buf.hasRay[i])
                            buf.proxy[i] = traceProxy(scene, p.cam, f.Kinv, f.origin, p.Th, int(i),
                                                      &fs.sealedFaces, &a.shellRegion);
                      });
  }
  const double tProxy = msSince(tStart);
  for (int step = f.pixelTop / 2; f.pixelInterp && step >= 1 && !stop(); step /= 2)
    tbb::parallel_for(
        tbb::blocked_range<int>(0, f.nTiles, 1), [&](const tbb::blocked_range<int>& range) {
          ThreadScratch& S = scratch.local();
          const kern::GemmScope gemmScope(gemmCfg);
          for (int tile = range.begin(); tile < range.end(); ++tile) {
            if (stop()) return;
            std::vector<RayState> rays;
            std::vector<GeometryPixel> shade;
            S.st.interpolatedPixels +=
                interpolateStep(f, step, buf.waiting[size_t(tile)], buf, &rays, &shade);
            std::vector<Shaded>& out = buf.tileShaded[size_t(tile)];
            const size_t from = out.size();
            shadeGeometryPixels(f, S, shade, out);
            sumShaded(out, from, buf);
            march(S, tile, rays, nullptr);
          }
        });

  NeuralFrame fr;
  NeuralRenderStats& st = fr.stats;
  st.gemm = kern::describe(gemmCfg);
  for (auto& s : scratch) {
    for (auto [dst, src] : {std::pair{&st.rays, &s.st.rays},
                            {&st.pairof, &s.st.pairof},
                            {&st.shading, &s.st.shading},
                            {&st.composite, &s.st.composite}}) {
      dst->ms += src->ms;
      dst->samples += src->samples;
      dst->macs += src->macs;
    }
    st.validRays += s.st.validRays;
    st.samples += s.st.samples;
    st.inBox += s.st.inBox;
    st.pairEvals += s.st.pairEvals;
    st.shaded += s.st.shaded;
    st.interpolatedPixels += s.st.interpolatedPixels;
    st.geometryShadedPixels += s.st.geometryShadedPixels;
  }
  if (cancelled || (p.cancelled && p.cancelled())) {
    st.cancelled = true;
    return fr;
  }
  if (p.samples) {
    p.samples->clear();
    for (auto& tr : buf.tileRecords) p.samples->insert(p.samples->end(), tr.begin(), tr.end());
  }
  const double tPasses = msSince(tStart);
  developFilm(f, buf, fr);
  st.wallMs = msSince(tStart);
  st.setupMs = tSetup;
  st.firstPassMs = tPass0 - tSetup;
  st.proxyMs = tProxy - tPass0;
  st.finerPassesMs = tPasses - tProxy;
  st.filmMs = st.wallMs - tPasses;
  return fr;
}

FrameInput mirrorInput(const FrameInput& in) {
  FrameInput m = in;
  for (int j = 0; j < 15; ++j) {
    m.pose45[3 * j + 1] = -in.pose45[3 * j + 1];
    m.pose45[3 * j + 2] = -in.pose45[3 * j + 2];
  }
  m.root = Vec3f(in.root.x(), -in.root.y(), -in.root.z());
  return m;
}

NeuralRenderParams mirrorParams(const NeuralRenderParams& p) {
  NeuralRenderParams m = p;
  const Eigen::DiagonalMatrix<float, 3> S(-1.f, 1.f, 1.f);
  m.cam.R = S * p.cam.R * S;
  m.cam.T = S * p.cam.T;
  m.cam.K(0, 2) = float(p.cam.width - 1) - p.cam.K(0, 2);
  m.cam.K(0, 1) = -p.cam.K(0, 1);  // (skew, 0 for every camera hvr builds)
  m.Th = S * p.Th;
  if (p.rayBox) {
    const auto& [lo, hi] = *p.rayBox;
    m.rayBox = std::make_pair(Vec3f(-hi.x(), lo.y(), lo.z()), Vec3f(-lo.x(), hi.y(), hi.z()));
  }
  return m;
}

void mirrorFrame(NeuralFrame* fr, const NeuralRenderParams& req, const FrameInput& reqIn, Side side,
                 float scale) {
  const int W = req.cam.width, H = req.cam.height;
  auto flip = [&](auto& v, int stride) {
    if (v.size() == size_t(W) * size_t(H) * size_t(stride)) flipLeftRight(&v, W, H, stride);
  };
  flip(fr->rgb, 3);
  flip(fr->albedo, 3);
  flip(fr->alpha, 1);
  flip(fr->illum, 1);
  flip(fr->rayMask, 1);
  flip(fr->interpolated, 1);
  Image& img = fr->image;
  for (Channel& c : img.channels) {
    flip(c.data, 1);
    if (c.name == "N.X")
      for (float& v : c.data) v = -v;
  }
  setFrameCamera(req.cam, scale, &img);
  // The avatar world's transl (renderNeural's header, either origin) is the request's mirrored: x
  // -> -x.
  Vec3f transl = req.Th / scale;
  TranslOrigin origin = req.translOrigin;
  if (auto it = img.attributes.find("pose"); it != img.attributes.end()) {
    const nlohmann::json rendered = nlohmann::json::parse(it->second);
    const auto& t = rendered.at("transl");
    transl = Vec3f(-t.at(0).get<float>(), t.at(1).get<float>(), t.at(2).get<float>());
  }
  nlohmann::json pose = poseJson(reqIn, transl, origin);
  pose["side"] = sideName(side);
  img.attributes["pose"] = pose.dump();
  img.attributes["mirrored"] = "rendered from the mirror image (the avatar is a " +
                               std::string(side == Side::Left ? "right" : "left") + " hand)";
}

InterpCalibration calibrateInterpolation(const Avatar& a, int poses, int maxStride, double gateDb,
                                         const std::function<void(int, int)>& progress,
                                         double pixelGateDb, double marginLossDb,
                                         double bf16GateDb) {
  if (!a.cfg.shell.valid)
    fail("interpolation calibration: the avatar has no shell margins (calibrate the shell first)");
  maxStride = std::clamp(maxStride, 1, 8);
  poses = std::clamp(poses, 1, 64);
  static constexpr float kTolerances[] = {0.025f, 0.05f, 0.1f, 0.2f};
  constexpr int nTol = int(std::size(kTolerances));
  static constexpr float kMargins[] = {0.4f, 0.3f, 0.25f, 0.2f, 0.15f};  // dm, largest first
  constexpr int nMar = int(std::size(kMargins));
  const auto keys = priorKeyPoses();
  std::vector<double> worstRgb(size_t(maxStride + 1), 1e9), worstAlpha(size_t(maxStride + 1), 1e9);
  std::vector<double> tolRgb(nTol, 1e9), tolAlpha(nTol, 1e9);
  int64_t samples[9] = {}, tolSamples[nTol] = {};
  const bool bfNative = kern::nativeBf16();
  const int total = poses * (maxStride + 1 + nTol + nMar + 1 + (bfNative ? 2 : 0));
  int done = 0;
  std::vector<FrameState> states;
  std::vector<FrameInput> inputs;  // (f32 states; the bf16 step builds its own)
  std::vector<NeuralRenderParams> params;
  std::vector<NeuralFrame> refs;
  for (int k = 0; k < poses; ++k) {
    // Halfway blends of neighbouring key poses, turned a little (not the test suite's held-out
    // poses).
    FrameInput in;
    in.seed = uint64_t(101 + k);
    const auto& p0 = keys[size_t(k % 8)];
    const auto& p1 = keys[size_t((k + 1) % 8)];
    for (int i = 0; i < 45; ++i) in.pose45[i] = 0.5f * (p0[size_t(i)] + p1[size_t(i)]);
    in.root = Vec3f(0.35f - 0.12f * float(k % 6), 0.25f * float(k % 3) - 0.25f, -0.1f);
    inputs.push_back(in);
    states.push_back(buildFrame(a, in));
    NeuralRenderParams p;
    autoFrame(states.back(), 64, 5.f, &p.cam, &p.Th);
    refs.push_back(renderNeural(a, states.back(), p));
    if (progress) progress(++done, total);
    p.sampling = Sampling::Fast;
    p.fastPixelTolerance = 0;  // the stride first, on its own
    p.fastBoneMargin = 0;      // stride and tolerance without a margin, whatever the avatar carries
    for (int s = 1; s <= maxStride; ++s) {
      p.fastInterpStride = s;
      const NeuralFrame fast = renderNeural(a, states.back(), p);
      worstRgb[size_t(s)] = std::min(worstRgb[size_t(s)], psnr(fast.rgb, refs.back().rgb));
      worstAlpha[size_t(s)] = std::min(worstAlpha[size_t(s)], psnr(fast.alpha, refs.back().alpha));
      samples[s] += fast.stats.samples;
      if (progress) progress(++done, total);
    }
    params.push_back(p);
  }
  InterpCalibration c;
  for (int s = 2;
       s <= maxStride && worstRgb[size_t(s)] >= gateDb && worstAlpha[size_t(s)] >= gateDb; ++s)
    c.stride = s;
  // Then the image-space tolerance with that stride (64x64 is the hardest case: the lattice steps
  // cover the most of the hand there).
  for (int k = 0; k < poses; ++k) {
    NeuralRenderParams p = params[size_t(k)];
    p.fastInterpStride = c.stride;
    for (int t = 0; t < nTol; ++t) {
      p.fastPixelTolerance = kTolerances[t];
      const NeuralFrame fast = renderNeural(a, states[size_t(k)], p);
      tolRgb[size_t(t)] = std::min(tolRgb[size_t(t)], psnr(fast.rgb, refs[size_t(k)].rgb));
      tolAlpha[size_t(t)] = std::min(tolAlpha[size_t(t)], psnr(fast.alpha, refs[size_t(k)].alpha));
      tolSamples[t] += fast.stats.samples;
      if (progress) progress(++done, total);
    }
  }
  for (int t = 0;
       t < nTol && tolRgb[size_t(t)] >= pixelGateDb && tolAlpha[size_t(t)] >= pixelGateDb; ++t)
    c.pixelTolerance = kTolerances[t];
  // Then the bone margin with both, largest first: each frame against itself without one.
  std::vector<double> marLoss(nMar, 0.0);
  int64_t marSamples[nMar + 1] = {};
  for (int k = 0; k < poses; ++k) {
    NeuralRenderParams p = params[size_t(k)];
    p.fastInterpStride = c.stride;
    p.fastPixelTolerance = c.pixelTolerance;
    const NeuralFrame base = renderNeural(a, states[size_t(k)], p);
    const double baseRgb = psnr(base.rgb, refs[size_t(k)].rgb),
                 baseAlpha = psnr(base.alpha, refs[size_t(k)].alpha);
    marSamples[nMar] += base.stats.pairEvals;
    if (progress) progress(++done, total);
    for (int m = 0; m < nMar; ++m) {
      p.fastBoneMargin = kMargins[m];
      const NeuralFrame fast = renderNeural(a, states[size_t(k)], p);
      marLoss[size_t(m)] =
          std::max({marLoss[size_t(m)], baseRgb - psnr(fast.rgb, refs[size_t(k)].rgb),
                    baseAlpha - psnr(fast.alpha, refs[size_t(k)].alpha)});
      marSamples[m] += fast.stats.pairEvals;
      if (progress) progress(++done, total);
    }
  }
  for (int m = 0; m < nMar && marLoss[size_t(m)] <= marginLossDb; ++m) c.boneMargin = kMargins[m];
  // Then bf16 with all three, beside f32 (the precision `auto` may pick for this avatar).
  double precRgb[2] = {1e9, 1e9}, precAlpha[2] = {1e9, 1e9};  // f32, bf16
  if (bfNative) {
    for (int k = 0; k < poses; ++k) {
      NeuralRenderParams p = params[size_t(k)];
      p.fastInterpStride = c.stride;
      p.fastPixelTolerance = c.pixelTolerance;
      p.fastBoneMargin = c.boneMargin;
      FrameInput in = inputs[size_t(k)];
      in.precision = kern::Precision::BF16;
      const FrameState bfState = buildFrame(a, in);
      for (int bf = 0; bf < 2; ++bf) {
        p.precision = bf ? PrecisionRequest::BF16 : PrecisionRequest::F32;
        const NeuralFrame fast = renderNeural(a, bf ? bfState : states[size_t(k)], p);
        precRgb[bf] = std::min(precRgb[bf], psnr(fast.rgb, refs[size_t(k)].rgb));
        precAlpha[bf] = std::min(precAlpha[bf], psnr(fast.alpha, refs[size_t(k)].alpha));
        if (progress) progress(++done, total);
      }
    }
    c.fastBf16 = precRgb[1] >= bf16GateDb && precAlpha[1] >= bf16GateDb ? 1 : 0;
  }
  std::string how = "interpolation stride " + std::to_string(c.stride) +
                    " (the largest whose worst frame of " + std::to_string(poses) +
                    " poses at 64x64 holds " + std::to_string(int(gateDb)) +
                    " dB against reference; worst rgb/alpha dB, samples by stride:";
  char buf[96];
  for (int s = 1; s <= maxStride; ++s) {
    std::snprintf(buf, sizeof buf, " %d: %.1f/%.1f, %lld;", s, worstRgb[size_t(s)],
                  worstAlpha[size_t(s)], (long long)samples[s]);
    how += buf;
  }
  how.back() = ')';
  std::snprintf(buf, sizeof buf,
                "; pixel tolerance %g (the largest holding %d dB with that stride; by tolerance:",
                c.pixelTolerance, int(pixelGateDb));
  how += buf;
  for (int t = 0; t < nTol; ++t) {
    std::snprintf(buf, sizeof buf, " %g: %.1f/%.1f, %lld;", kTolerances[t], tolRgb[size_t(t)],
                  tolAlpha[size_t(t)], (long long)tolSamples[t]);
    how += buf;
  }
  how.back() = ')';
  char mbuf[200];
  std::snprintf(mbuf, sizeof mbuf,
                "; bone margin %g mm (the smallest costing no frame more than %g dB; worst loss "
                "dB, pair evaluations by margin: off %lld;",
                100 * c.boneMargin, marginLossDb, (long long)marSamples[nMar]);
  how += mbuf;
  for (int m = 0; m < nMar; ++m) {
    std::snprintf(buf, sizeof buf, " %g mm: %.2f, %lld;", 100 * kMargins[m], marLoss[size_t(m)],
                  (long long)marSamples[m]);
    how += buf;
  }
  how.back() = ')';
  if (bfNative) {
    std::snprintf(mbuf, sizeof mbuf,
                  "; fast sampling in bf16 %s the %g dB gate (worst frame rgb/alpha dB: bf16 "
                  "%.1f/%.1f, f32 %.1f/%.1f)",
                  c.fastBf16 ? "holds" : "fails", bf16GateDb, precRgb[1], precAlpha[1], precRgb[0],
                  precAlpha[0]);
    how += mbuf;
  } else {
    how += "; fast sampling in bf16 not measured (this CPU has no native bf16)";
  }
  c.how = how;
  return c;
}

}  // namespace hvr
