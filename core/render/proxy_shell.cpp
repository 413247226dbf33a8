#include "core/render/proxy_shell.h"

#include <embree3/rtcore.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <sstream>

#include "core/base/error.h"
#include "core/geometry/embree_mesh.h"
#include "kernels/knn.h"

namespace hvr {

namespace {
// tools/hvrtools/pose_prior.py LIMIT: max flexion per finger segment (proximal, middle, distal),
// radians.
constexpr float kJointLimit[3] = {1.6f, 1.9f, 1.4f};
// A scene over (V, F): refitted from the avatar's pool when the state has one, else built.
std::shared_ptr<const EmbreeMesh> sceneOver(const FrameScenes& c, const MatX3f& V,
                                            const MatX3i& F) {
  return c.pool ? c.pool->acquire(V, F) : std::make_shared<const EmbreeMesh>(V, F);
}
}  // namespace

MatX3f outwardVertexNormals(const MatX3f& V, const MatX3i& F, float* orientation) {
  MatX3f N = MatX3f::Zero(V.rows(), 3);
  double vol = 0;
  for (Eigen::Index f = 0; f < F.rows(); ++f) {
    const Vec3f a = V.row(F(f, 0)), b = V.row(F(f, 1)), c = V.row(F(f, 2));
    const Vec3f n = (b - a).cross(c - a);  // |n| = 2 x area: area weighting
    for (int k = 0; k < 3; ++k) N.row(F(f, k)) += n.transpose();
    vol += double(a.dot(b.cross(c)));
  }
  const float s = vol < 0 ? -1.f : 1.f;
  if (orientation) *orientation = s;
  for (Eigen::Index v = 0; v < N.rows(); ++v) {
    const float l = N.row(v).norm();
    if (l > 0) N.row(v) *= s / l;
  }
  return N;
}

ProxyShell::ProxyShell(const FrameState& fs, const ShellMargins& m) {
  const MatX3f& V = fs.posed;
  const MatX3i& F = fs.sealedFaces;
  if (m.perVertex.size() != size_t(V.rows()))
    fail("proxy shell: ", m.perVertex.size(), " margins for ", V.rows(), " proxy vertices");
  float orientation = 1.f;
  const MatX3f N = outwardVertexNormals(V, F, &orientation);
  MatX3f Vi(V.rows(), 3);
  for (Eigen::Index v = 0; v < V.rows(); ++v)
    Vi.row(v) = V.row(v) + m.perVertex[size_t(v)] * N.row(v);
  faceN_.resize(F.rows(), 3);
  for (Eigen::Index f = 0; f < F.rows(); ++f) {
    const Vec3f ai = Vi.row(F(f, 0)), bi = Vi.row(F(f, 1)), ci = Vi.row(F(f, 2));
    faceN_.row(f) = orientation * (bi - ai).cross(ci - ai).transpose();
  }
  mesh_ = sceneOver(*fs.scenes, Vi, F);
}

ProxyShell::~ProxyShell() = default;

std::shared_ptr<const EmbreeMesh> sealedProxyScene(const FrameState& fs) {
  FrameScenes& c = *fs.scenes;
  std::lock_guard<std::mutex> lock(c.sealedMu);
  if (!c.sealed) c.sealed = sceneOver(c, fs.posed, fs.sealedFaces);
  return c.sealed;
}

std::shared_ptr<const ProxyShell> coarseGuardScene(const FrameState& fs) {
  FrameScenes& c = *fs.scenes;
  std::lock_guard<std::mutex> lock(c.guardMu);
  if (!c.guard) {
    ShellMargins m;
    m.valid = true;
    m.perVertex.assign(size_t(fs.posed.rows()), kCoarseGuard);
    c.guard = std::make_shared<const ProxyShell>(fs, m);
  }
  return c.guard;
}

std::shared_ptr<const ProxyShell> proxyShellScene(const FrameState& fs, const ShellMargins& m) {
  FrameScenes& c = *fs.scenes;
  std::lock_guard<std::mutex> lock(c.shellMu);
  if (c.shell && c.shellMargins == m.perVertex) return c.shell;
  auto shell = std::make_shared<const ProxyShell>(fs, m);
  if (!c.shell) {
    c.shell = shell;
    c.shellMargins = m.perVertex;
  }
  return shell;
}

namespace {

// Every candidate hit of one traversal, rejected so that the traversal goes on: the shell's
// crossings along a ray in one query instead of one closest-hit query per crossing.
struct HitCollector {
  RTCIntersectContext ctx;  // first member: the filter gets a pointer to it
  static constexpr int kCap = 64;
  int n = 0;
  float tMin = std::numeric_limits<float>::infinity();
  std::pair<float, unsigned> hit[kCap];  // (t, primitive)
};

void collectHits(const RTCFilterFunctionNArguments* args) {
  auto* c = reinterpret_cast<HitCollector*>(args->context);
  for (unsigned i = 0; i < args->N; ++i) {
    if (args->valid[i] != -1) continue;
    const float t = RTCRayN_tfar(args->ray, args->N, i);
    if (c->n < HitCollector::kCap) c->hit[c->n] = {t, RTCHitN_primID(args->hit, args->N, i)};
    ++c->n;
    c->tMin = std::min(c->tMin, t);
    args->valid[i] = 0;
  }
}

}  // namespace

int ProxyShell::intervals(const Vec3f& o, const Vec3f& d, float tmin, float tmax, float* t0,
                          float* t1) const {
  // Every crossing of the inflated shell along the ray (the camera is outside it), entering or
  // leaving by the inflated face's orientation, in ascending t; a crossing at the same t as the one
  // before it (an edge shared by two faces) counts once.
  constexpr int kMaxHits = 32;
  float ht[kMaxHits];
  int hs[kMaxHits];
  int n = 0, sum = 0;
  HitCollector hc;
  rtcInitIntersectContext(&hc.ctx);
  hc.ctx.filter = collectHits;
  RTCRayHit rh = makeRayHit(o, d, 0.f);
  rtcIntersect1(mesh_->scene(), &hc.ctx, &rh);
  const int got = std::min(hc.n, HitCollector::kCap);
  std::sort(hc.hit, hc.hit + got);  // by t, then primitive (deterministic at ties)
  bool overflow = hc.n > HitCollector::kCap;
  for (int i = 0; i < got && !overflow; ++i) {
    if (n > 0 && !(hc.hit[i].first > ht[n - 1])) continue;
    if (n == kMaxHits) {
      overflow = true;
      break;
    }
    ht[n] = hc.hit[i].first;
    hs[n] = faceN_.row(hc.hit[i].second).dot(d.transpose()) < 0 ? +1 : -1;  // entering : leaving
    sum += hs[n];
    ++n;
  }
  if (overflow) ht[0] = hc.tMin;
  if (n == 0 && !overflow) return 0;
  // Crossings that alternate in, out, in, out... bound the intervals inside and the gaps between
  // them can be skipped. A folded shell (inflation in concave regions) can cross in, in, out, out,
  // where the gaps are not trustworthy: one interval from the first crossing to the last. Unpaired
  // crossings (grazing hits, too many crossings): from the first crossing on.
  bool alternating = true;
  for (int i = 0; i < n; ++i) alternating = alternating && hs[i] == (i % 2 == 0 ? +1 : -1);
  int k = 0;
  if (overflow || sum != 0) {
    t0[k] = ht[0];
    t1[k++] = std::numeric_limits<float>::infinity();
  } else if (!alternating) {
    t0[k] = ht[0];
    t1[k++] = ht[n - 1];
  } else {
    for (int i = 0; i < n; i += 2) {
      if (k == kMaxIntervals) {
        t1[k - 1] = ht[i + 1];  // merge into the last interval
      } else {
        t0[k] = ht[i];
        t1[k++] = ht[i + 1];
      }
    }
  }
  int m = 0;
  for (int i = 0; i < k; ++i) {
    const float a = std::max(t0[i], tmin), b = std::min(t1[i], tmax);
    if (a <= b) {
      t0[m] = a;
      t1[m] = b;
      ++m;
    }
  }
  return m;
}

std::vector<std::array<float, 45>> priorKeyPoses() {
  // tools/hvrtools/pose_prior.py key_poses(): curls of index, middle, pinky, ring, thumb.
  const float curls[8][5] = {{0, 0, 0, 0, 0},
                             {0.15f, 0.2f, 0.3f, 0.25f, 0.1f},
                             {0.95f, 0.95f, 0.95f, 0.95f, 0.7f},
                             {0, 0.9f, 0.9f, 0.9f, 0.6f},
                             {0.45f, 0.1f, 0.2f, 0.15f, 0.5f},
                             {0.55f, 0.05f, 0.05f, 0.05f, 0.55f},
                             {0.95f, 0.95f, 0.95f, 0.95f, 0},
                             {0, 0, 0.9f, 0.9f, 0.6f}};
  const Vec3f flex(0, 0, 1), thumb = Vec3f(0, -0.5f, 0.85f).normalized();
  std::vector<std::array<float, 45>> out;
  for (const auto& c : curls) {
    std::array<float, 45> p{};
    for (int f = 0; f < 5; ++f) {
      const bool isThumb = f == 4;
      for (int j = 0; j < 3; ++j) {
        const Vec3f aa =
            (isThumb ? thumb : flex) * (c[f] * kJointLimit[j] * (isThumb ? 0.6f : 1.f));
        for (int x = 0; x < 3; ++x) p[size_t(9 * f + 3 * j + x)] = aa[x];
      }
    }
    out.push_back(p);
  }
  return out;
}

ShellMargins calibrateShell(const Avatar& a, const CalibrateOptions& opt) {
  static const float kOut[] = {0.005f, 0.01f, 0.015f, 0.02f, 0.03f, 0.04f, 0.05f, 0.06f, 0.08f,
                               0.1f,   0.12f, 0.15f,  0.2f,  0.25f, 0.3f,  0.4f,  0.5f};
  constexpr int nOut = int(sizeof kOut / sizeof kOut[0]);
  constexpr int nIn = 12;  // 1 mm .. 12 mm inside
  constexpr float kOccEps = 1e-3f, kTransEps = 1e-4f, kSafety = 1.25f;
  // Rest, the key poses, then pose-prior samples (finger-level composition of two key-pose draws,
  // blended, clipped to the joint limits, as tools/hvrtools/pose_prior.py sample()).
  auto poses = priorKeyPoses();
  const auto keys = poses;
  for (int n = 0; int(poses.size()) + 1 < opt.poses; ++n) {
    std::array<float, 45> comp[2];
    for (auto& c : comp)
      for (int f = 0; f < 5; ++f) {
        const auto& kp = keys[std::min<size_t>(
            7,
            size_t(hashUniform(opt.seed, 5000 + uint64_t(n), uint64_t(f + (&c - comp) * 5)) * 8))];
        for (int j = 0; j < 9; ++j) c[size_t(9 * f + j)] = kp[size_t(9 * f + j)];
      }
    const float al = float(hashUniform(opt.seed, 6000, uint64_t(n)));
    std::array<float, 45> p{};
    for (int j = 0; j < 15; ++j) {
      Vec3f v;
      for (int x = 0; x < 3; ++x)
        v[x] = (1 - al) * comp[0][size_t(3 * j + x)] + al * comp[1][size_t(3 * j + x)];
      const float lim = kJointLimit[j % 3], ang = v.norm();
      if (ang > lim) v *= lim / ang;
      for (int x = 0; x < 3; ++x) p[size_t(3 * j + x)] = v[x];
    }
    poses.push_back(p);
  }
  const int nPoses = std::clamp(opt.poses, 1, int(poses.size()) + 1);
  const int NV = a.numVertices() + 1;
  std::vector<float> need(
      size_t(NV), -1.f);  // per vertex: -1 never the nearest of a probe, else the margin it needs
  bool saturated = false;
  int64_t opaque = 0, probedIn = 0, probes = 0;
  float inside = 0;
  MatX3i faces;
  for (int pi = 0; pi < nPoses; ++pi) {
    FrameInput in;
    in.seed = opt.seed + uint64_t(pi);
    if (pi > 0)
      for (int i = 0; i < 45; ++i) in.pose45[i] = poses[size_t(pi - 1)][size_t(i)];
    const FrameState fs = buildFrame(a, in);
    faces = fs.sealedFaces;
    const MatX3f& V = fs.posed;
    const MatX3f N = outwardVertexNormals(V, fs.sealedFaces);
    kern::AnchorGrid grid;
    grid.build(V.data(), int(V.rows()));
    std::vector<int> probe;
    for (int i = 0; i < std::min(opt.probesPerPose, NV); ++i)
      probe.push_back(
          std::min(NV - 1, int(hashUniform(opt.seed, 977 + uint64_t(pi), uint64_t(i)) * NV)));
    const int P = int(probe.size()), per = nOut + nIn;
    std::vector<float> x(size_t(P) * per * 3), occ(size_t(P) * per), soft(size_t(P) * per * 16);
    std::vector<uint8_t> use(size_t(P) * per, 0);
    std::vector<int32_t> nearest(size_t(P) * per);
    std::vector<float> offset(size_t(P) * per);
    for (int i = 0; i < P; ++i) {
      const int v = probe[size_t(i)];
      const Vec3f p = V.row(v), n = N.row(v);
      for (int j = 0; j < per; ++j) {
        const float dist = j < nOut ? kOut[j] : -0.01f * float(j - nOut + 1);
        const Vec3f q = p + dist * n;
        for (int c = 0; c < 3; ++c) x[(size_t(i) * per + size_t(j)) * 3 + size_t(c)] = q[c];
        int32_t idx[4];
        float d2[4];
        grid.query4(q.data(), idx, d2);
        const float off = (q - Vec3f(V.row(idx[0]))).dot(Vec3f(N.row(idx[0])));
        nearest[size_t(i) * per + size_t(j)] = idx[0];
        offset[size_t(i) * per + size_t(j)] = off;
        // Outward probes count for their nearest proxy vertex (which may lie on another part of the
        // hand: the field between fingers belongs to whichever surface is closest); inward probes
        // while they are still on the inner side.
        use[size_t(i) * per + size_t(j)] = j < nOut ? off > 0 : off <= 0;
      }
    }
    const int total = P * per;
    tbb::parallel_for(tbb::blocked_range<int>(0, total, 2048),
                      [&](const tbb::blocked_range<int>& r) {
                        kern::PairOFScratch s;
                        kern::pairofBatch(a.pairof, fs.pairof, &x[size_t(3 * r.begin())],
                                          int(r.size()), &occ[size_t(r.begin())],
                                          &soft[size_t(16 * r.begin())], nullptr, s, nullptr);
                      });
    for (int i = 0; i < P; ++i) {
      const int v = probe[size_t(i)];
      need[size_t(v)] = std::max(need[size_t(v)], 0.f);
      for (int j = 0; j < nOut; ++j) {
        const size_t o = size_t(i) * per + size_t(j);
        if (!use[o]) continue;
        const int nv = nearest[o];
        need[size_t(nv)] = std::max(need[size_t(nv)], 0.f);
        if (occ[o] > kOccEps) {
          // The threshold is crossed somewhere before the next probe: ask for that one's offset.
          if (j == nOut - 1) saturated = true;
          const float step = j + 1 < nOut ? kOut[j + 1] - kOut[j] : 0.f;
          need[size_t(nv)] = std::max(need[size_t(nv)], offset[o] + step);
        }
      }
      ++probes;
      float T = 1.f;
      bool reached = false;
      for (int j = nOut; j < per && use[size_t(i) * per + size_t(j)]; ++j) {
        T *= 1.f - occ[size_t(i) * per + size_t(j)];
        if (T < kTransEps) {
          inside = std::max(inside, 0.01f * float(j - nOut + 1));
          reached = true;
          break;
        }
      }
      if (use[size_t(i) * per + size_t(nOut)]) {
        ++probedIn;
        opaque += reached;
      }
    }
    if (opt.progress) opt.progress(pi + 1, nPoses);
  }
  ShellMargins m;
  m.valid = true;
  std::vector<float> mv(size_t(NV), -1.f);
  int64_t reachedV = 0;
  for (int v = 0; v < NV; ++v)
    if (need[size_t(v)] >= 0) {
      ++reachedV;
      mv[size_t(v)] = std::max(need[size_t(v)], kOut[0]);
    }
  for (int ring = 0; ring < 2; ++ring) {  // dilate (max) over mesh neighbours
    std::vector<float> next = mv;
    for (Eigen::Index f = 0; f < faces.rows(); ++f) {
      float fm = -1.f;
      for (int k = 0; k < 3; ++k) fm = std::max(fm, mv[size_t(faces(f, k))]);
      for (int k = 0; k < 3; ++k)
        next[size_t(faces(f, k))] = std::max(next[size_t(faces(f, k))], fm);
    }
    mv.swap(next);
  }
  const std::array<float, 17> reached = shellRegionMaxima(mv, a.shellRegion);
  m.perVertex.resize(size_t(NV));
  for (int v = 0; v < NV; ++v)
    m.perVertex[size_t(v)] =
        kSafety * (mv[size_t(v)] >= 0 ? mv[size_t(v)] : reached[a.shellRegion[size_t(v)]]);
  m.outside = shellRegionMaxima(m.perVertex, a.shellRegion);
  m.inside = inside;
  m.opaqueFraction = probedIn ? float(double(opaque) / double(probedIn)) : 0.f;
  std::ostringstream how;
  how << "hvr calibrate: " << nPoses
      << " poses (rest, the pose prior's 8 key poses, then its compositions), " << probes
      << " vertex probes (" << reachedV << " of " << NV
      << " vertices), outward at 0.5-50 mm, occupancy > " << kOccEps
      << " -> the nearest proxy vertex needs the next probe's offset, dilated 2 rings, x "
      << kSafety << "; inside at 1 mm steps, transmittance < " << kTransEps
      << (saturated
              ? "; WARNING: the field exceeds the threshold at 5 cm somewhere (margin saturated)"
              : "");
  m.how = how.str();
  return m;
}

}  // namespace hvr
