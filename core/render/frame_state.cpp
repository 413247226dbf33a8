#include "core/render/frame_state.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <optional>

#include "core/base/error.h"
#include "core/base/random.h"
#include "core/geometry/embree_mesh.h"
#include "kernels/gemm.h"

namespace hvr {

using kern::RowMat;

namespace {
using Clock = std::chrono::steady_clock;
double ms(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

// Area-weighted samples on `faces` of the posed mesh: n points with their face normals.
void sampleFaces(const MatX3f& V, const std::vector<std::array<int32_t, 3>>& faces, int n,
                 uint64_t seed, uint64_t stream, RowMat& out, int row0) {
  std::vector<double> cdf(faces.size());
  double acc = 0;
  for (size_t f = 0; f < faces.size(); ++f) {
    const Vec3f a = V.row(faces[f][0]), b = V.row(faces[f][1]), c = V.row(faces[f][2]);
    acc += 0.5 * double((b - a).cross(c - a).norm());
    cdf[f] = acc;
  }
  for (int i = 0; i < n; ++i) {
    const double r = hashUniform(seed, stream, uint64_t(3 * i)) * acc;
    size_t f = size_t(std::upper_bound(cdf.begin(), cdf.end(), r) - cdf.begin());
    f = std::min(f, faces.size() - 1);
    const float u = float(hashUniform(seed, stream, uint64_t(3 * i + 1)));
    const float v = float(hashUniform(seed, stream, uint64_t(3 * i + 2)));
    const float su = std::sqrt(u);
    const Vec3f a = V.row(faces[f][0]), b = V.row(faces[f][1]), c = V.row(faces[f][2]);
    const Vec3f p = (1.f - su) * a + (su * (1.f - v)) * b + (su * v) * c;
    Vec3f nrm = (b - a).cross(c - b);
    const float l = nrm.norm();
    if (l > 0) nrm /= l;
    out.row(row0 + i).head<3>() = p.transpose();
    out.row(row0 + i).tail<3>() = nrm.transpose();
  }
}
}  // namespace

double hashUniform(uint64_t seed, uint64_t stream, uint64_t index) {
  uint64_t h = mix64(seed ^ mix64(stream * 0x632be59bd9b4e019ull + mix64(index)));
  return double(h >> 11) * (1.0 / 9007199254740992.0);
}

FrameState buildFrame(const Avatar& a, const FrameInput& in) {
  const AvatarConfig& c = a.cfg;
  const HandModel& h = a.hd;
  const int V = h.numVertices();
  FrameState fs;
  if (!in.pose45.allFinite() || !in.root.allFinite()) fail("frame: pose has a non-finite value");
  fs.input = in;
  fs.input.partSamples = nullptr;
  fs.injected = in.partSamples != nullptr;
  // 1. pose conventions: theta' = theta + offset, full pose [root, theta'].
  Eigen::Matrix<float, 45, 1> th = in.pose45;
  if (!in.poseHasOffset) th.array() += c.poseOffset;
  fs.fullPose[0] = in.root.x();
  fs.fullPose[1] = in.root.y();
  fs.fullPose[2] = in.root.z();
  for (int i = 0; i < 45; ++i) fs.fullPose[size_t(3 + i)] = th[i];
  // 2. M_shape offsets over all template vertices (the pose columns folded into the first bias).
  auto t0 = Clock::now();
  {
    const kern::Dense& l0 = a.deformer[0];
    const Eigen::Index pe = a.vertDict.cols();
    kern::RowVec b0 = l0.b;
    for (int i = 0; i < 45; ++i) b0 += th[i] * l0.Wt.row(pe + i);
    // Blocks of vertices in parallel (fixed blocks: the same bytes for any thread count), ReLU
    // fused.
    constexpr int kBlock = Avatar::kDeformBlock;
    if (a.deformBase.rows() != V || a.deformBase.cols() != l0.out())
      fail("frame: the avatar's M_shape base is (", a.deformBase.rows(), ", ", a.deformBase.cols(),
           "), expected (", V, ", ", l0.out(), ")");
    RowMat off(V, 3);
    tbb::parallel_for(tbb::blocked_range<int>(0, (V + kBlock - 1) / kBlock, 1),
                      [&](const tbb::blocked_range<int>& r) {
                        RowMat x, y;
                        for (int blk = r.begin(); blk < r.end(); ++blk) {
                          const int v0 = blk * kBlock, n = std::min(kBlock, V - v0);
                          x = a.deformBase.middleRows(v0, n);
                          x.rowwise() += b0;
                          kern::reluInPlace(x);
                          for (int l = 1; l < 4; ++l) {
                            kern::matmul(x, a.deformer[size_t(l)], y, kern::Act::Relu);
                            x.swap(y);
                          }
                          kern::dense(a.deformer[4], x, y);
                          off.middleRows(v0, n) = y;
                        }
                      });
    const RowMat& y = off;
    fs.shaped = h.v_template + MatX3f(y);
    double macs = 0;  // (the vertex encodings' product is the avatar's, made at load)
    for (int l = 1; l < 5; ++l)
      macs += double(V) * a.deformer[size_t(l)].in() * a.deformer[size_t(l)].out();
    fs.timings.deformMacs = macs;
  }
  // 3. re-centre so the regressed joint `centerJoint` does not move.
  {
    const Eigen::RowVector3f js = h.J_regressor.row(c.centerJoint) * fs.shaped;
    const Eigen::RowVector3f jt = h.J_regressor.row(c.centerJoint) * h.v_template;
    fs.shaped.rowwise() -= (js - jt);
  }
  fs.timings.deformMs = ms(t0);
  // 4-8. MANO-HD forward (joints, Rodrigues, pose blend shapes, FK, LBS).
  t0 = Clock::now();
  Eigen::Matrix<float, 16, 3, Eigen::RowMajor> P;
  for (int k = 0; k < 16; ++k)
    P.row(k) << fs.fullPose[size_t(3 * k)], fs.fullPose[size_t(3 * k + 1)],
        fs.fullPose[size_t(3 * k + 2)];
  HandOutput o = forwardShaped(h, fs.shaped, P, Vec3f::Zero());
  // 9. centre on the posed centre joint, scale, add the module translation.
  const Vec3f centre = o.transforms[size_t(c.centerJoint)].topRightCorner<3, 1>();
  fs.posed.resize(V + 1, 3);
  for (int v = 0; v < V; ++v)
    fs.posed.row(v) = ((Vec3f(o.vertices.row(v)) - centre) * c.scale + a.transl).transpose();
  fs.manoOrigin = -centre * c.scale + a.transl;
  // 10. seal vertex = mean of the wrist loop.
  auto sealVertex = [&](MatX3f& M) {
    Vec3f seal = Vec3f::Zero();
    for (int i : c.sealLoop) seal += M.row(i).transpose();
    if (!c.sealLoop.empty()) seal /= float(c.sealLoop.size());
    M.row(V) = seal.transpose();
  };
  sealVertex(fs.posed);
  fs.sealedFaces = h.faces;
  {
    MatX3f tmp = fs.posed.topRows(V);
    sealMesh(c.sealLoop, &tmp, &fs.sealedFaces);
  }
  // The avatar's refittable scenes, their trees fixed by the sealed template (rest pose).
  if (a.proxyScenes) {
    ProxySceneSlot& slot = *a.proxyScenes;
    std::call_once(slot.once, [&] {
      MatX3f canon(V + 1, 3);
      canon.topRows(V) = h.v_template * c.scale;
      sealVertex(canon);
      slot.pool = std::make_shared<RefitScenePool>(std::move(canon), fs.sealedFaces);
    });
    fs.scenes->pool = slot.pool;
  }
  // Joints 0..15 and the distal vertices 16..20.
  for (int k = 0; k < 16; ++k)
    fs.joints.row(k) =
        ((Vec3f(o.transforms[size_t(k)].topRightCorner<3, 1>()) - centre) * c.scale + a.transl)
            .transpose();
  for (int t = 0; t < 5; ++t) fs.joints.row(16 + t) = fs.posed.row(c.distal[size_t(t)]);
  // Bone transforms and padded boxes.
  kern::PairOFFrame& pf = fs.pairof;
  for (int k = 0; k < 16; ++k) {
    const Mat3f R = o.skinning[size_t(k)].topLeftCorner<3, 3>();
    const Vec3f J = fs.joints.row(k).transpose();
    Mat4f B = Mat4f::Identity();
    B.topLeftCorner<3, 3>() = R.transpose();
    B.topRightCorner<3, 1>() = -R.transpose() * J;
    fs.boneTrans[size_t(k)] = B;
    Vec3f lo = Vec3f::Constant(1e30f), hi = Vec3f::Constant(-1e30f);
    for (int id : a.tightVerts[size_t(k)]) {
      const Vec3f q = R.transpose() * (Vec3f(fs.posed.row(id)) - J);
      lo = lo.cwiseMin(q);
      hi = hi.cwiseMax(q);
    }
    fs.boxCenter[size_t(k)] = 0.5f * (lo + hi);
    fs.boxSize[size_t(k)] = (hi - lo).cwiseAbs() * c.bboxPadding;
    pf.bones[size_t(k)] = {R, J, fs.boxCenter[size_t(k)], 0.5f * fs.boxSize[size_t(k)]};
  }
  fs.timings.lbsMs = ms(t0);
  // Part surface samples (bone frame) -> Q_part codes.
  t0 = Clock::now();
  const int ns = c.nTight + c.nExtended;
  const int L = a.pairof.part.fcC.out();
  pf.z.resize(16, L);
  // The 16 parts are independent (own samples, own code row): one task each, the same numbers for
  // any thread count. (Serial, this was 5.5 ms of a live frame's 16 ms of frame state on 2
  // threads.)
  // In bf16 (fast bf16 renders) the codes run on the best bf16 GEMM, each task setting its own
  // thread's configuration. M_shape above stays f32 whatever the precision: the posed mesh (the
  // proxy, the bone boxes, automatic framing, mesh export) does not depend on it.
  const kern::GemmConfig bfPart{kern::bestBackend(kern::Precision::BF16), kern::Precision::BF16};
  auto part = [&](int k) {
    std::optional<kern::GemmScope> scope;
    if (in.precision == kern::Precision::BF16) scope.emplace(bfPart);
    RowMat& S = fs.partSamples[size_t(k)];
    if (in.partSamples) {
      S = (*in.partSamples)[size_t(k)];
      if (S.rows() != ns || S.cols() != 6)
        fail("frame: injected part samples of part ", k, " have shape (", S.rows(), ", ", S.cols(),
             "), expected (", ns, ", 6)");
    } else {
      RowMat W(ns, 6);
      sampleFaces(fs.posed, a.tightFaces[size_t(k)], c.nTight, in.seed, uint64_t(2 * k), W, 0);
      sampleFaces(fs.posed, a.extendedFaces[size_t(k)], c.nExtended, in.seed, uint64_t(2 * k + 1),
                  W, c.nTight);
      const Mat3f Rt = pf.bones[size_t(k)].R.transpose();
      const Vec3f J = pf.bones[size_t(k)].J;
      S.resize(ns, 6);
      for (int i = 0; i < ns; ++i) {
        S.row(i).head<3>() = (Rt * (Vec3f(W.row(i).head<3>().transpose()) - J)).transpose();
        S.row(i).tail<3>() = (Rt * Vec3f(W.row(i).tail<3>().transpose())).transpose();
      }
    }
    pf.z.row(k) = kern::encodePart(a.pairof.part, S);
  };
  tbb::parallel_for(0, 16, part);
  kern::prepareLocalLatents(a.pairof, &pf);
  {
    const auto& p = a.pairof.part;
    double m = double(p.fcPos.in()) * p.fcPos.out();
    for (auto& b : p.blk)
      m += double(b.fc0.in()) * b.fc0.out() + double(b.fc1.in()) * b.fc1.out() +
           double(b.shortcut.in()) * b.shortcut.out();
    fs.timings.encodeMacs = 16.0 * ns * m + 16.0 * p.fcC.in() * p.fcC.out();
  }
  fs.timings.encodeMs = ms(t0);
  // Posed anchors and the k-NN grid; SELF per-frame folding.
  t0 = Clock::now();
  const int A = int(a.anchorFaces.size());
  fs.anchors.resize(A, 3);
  for (int i = 0; i < A; ++i) {
    const auto& f = a.anchorFaces[size_t(i)];
    const auto& w = a.anchorBary[size_t(i)];
    fs.anchors.row(i) =
        w[0] * fs.posed.row(f[0]) + w[1] * fs.posed.row(f[1]) + w[2] * fs.posed.row(f[2]);
  }
  fs.grid.build(fs.anchors.data(), A);
  kern::prepareSelfFrame(a.self, fs.fullPose.data(), &fs.self);
  fs.timings.anchorsMs = ms(t0);
  return fs;
}

}  // namespace hvr
