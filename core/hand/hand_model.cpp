#include "core/hand/hand_model.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <map>
#include <unordered_map>

#include "core/base/error.h"
#include "core/formats/safetensors.h"

namespace hvr {

const char* const kJointNames[kNumJoints] = {
    "wrist",  "index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1",
    "pinky2", "pinky3", "ring1",  "ring2",  "ring3",   "thumb1",  "thumb2",  "thumb3"};

const char* sideName(Side s) { return s == Side::Right ? "right" : "left"; }

namespace {
template <typename M>
void checkFinite(const M& m, const char* name) {
  for (Eigen::Index i = 0; i < m.size(); ++i)
    if (!std::isfinite(double(m.data()[i])))
      fail("hand model: array '", name, "' has a non-finite value at flat index ", i);
}
void checkShape(const char* name, Eigen::Index r, Eigen::Index c, Eigen::Index er,
                Eigen::Index ec) {
  if (r != er || c != ec)
    fail("hand model: array '", name, "' has shape (", r, ", ", c, "), expected (", er, ", ", ec,
         ")");
}
}  // namespace

void HandModel::validate() const {
  const Eigen::Index V = v_template.rows();
  if (V < 4) fail("hand model: 'v_template' has ", V, " vertices, expected at least 4");
  if (faces.rows() < 1) fail("hand model: 'faces' is empty");
  checkShape("weights", weights.rows(), weights.cols(), V, kNumJoints);
  checkShape("J_regressor", J_regressor.rows(), J_regressor.cols(), kNumJoints, V);
  if (shapedirs.rows() != 3 * V)
    fail("hand model: array 'shapedirs' has ", shapedirs.rows() / 3, " vertices, expected ", V);
  checkShape("posedirs", posedirs.rows(), posedirs.cols(), 3 * V, kNumPoseFeatures);
  if (hands_mean.size() != 45)
    fail("hand model: array 'hands_mean' has length ", hands_mean.size(), ", expected 45");
  checkShape("hands_components", hands_components.rows(), hands_components.cols(), 45, 45);
  checkFinite(v_template, "v_template");
  checkFinite(weights, "weights");
  checkFinite(J_regressor, "J_regressor");
  checkFinite(shapedirs, "shapedirs");
  checkFinite(posedirs, "posedirs");
  checkFinite(hands_mean, "hands_mean");
  checkFinite(hands_components, "hands_components");
  for (Eigen::Index i = 0; i < faces.size(); ++i)
    if (faces.data()[i] < 0 || faces.data()[i] >= V)
      fail("hand model: 'faces' entry ", i, " is ", faces.data()[i],
           ", expected a vertex id in [0, ", V, ")");
  for (Eigen::Index v = 0; v < V; ++v) {
    float s = weights.row(v).sum();
    if (std::abs(s - 1.f) > 1e-3f)
      fail("hand model: 'weights' row ", v, " sums to ", s, ", expected 1");
    if (weights.row(v).minCoeff() < -1e-6f)
      fail("hand model: 'weights' row ", v, " has a negative entry");
  }
  for (int j = 0; j < kNumJoints; ++j) {
    float s = J_regressor.row(j).sum();
    if (std::abs(s - 1.f) > 1e-3f)
      fail("hand model: 'J_regressor' row ", j, " sums to ", s, ", expected 1");
  }
  if (parents[0] != -1) fail("hand model: 'parents'[0] is ", parents[0], ", expected -1 (root)");
  for (int j = 1; j < kNumJoints; ++j)
    if (parents[j] < 0 || parents[j] >= j)
      fail("hand model: 'parents'[", j, "] is ", parents[j], ", expected a parent id in [0, ", j,
           ")");
  for (int t = 0; t < 5; ++t)
    if (tip_ids[t] < 0 || tip_ids[t] >= V)
      fail("hand model: 'tip_ids'[", t, "] is ", tip_ids[t], ", expected a vertex id in [0, ", V,
           ")");
  for (int s : seal_loop)
    if (s < 0 || s >= V)
      fail("hand model: 'seal_loop' entry ", s, " is not a vertex id in [0, ", V, ")");
}

TensorFile HandModel::toTensorFile() const {
  TensorFile f;
  const int64_t V = v_template.rows();
  f.tensors["v_template"] = Tensor::fromFloat({V, 3}, v_template.data());
  f.tensors["faces"] = Tensor::fromInt32({faces.rows(), 3}, faces.data());
  f.tensors["weights"] = Tensor::fromFloat({V, kNumJoints}, weights.data());
  f.tensors["J_regressor"] = Tensor::fromFloat({kNumJoints, V}, J_regressor.data());
  f.tensors["shapedirs"] = Tensor::fromFloat({V, 3, shapedirs.cols()}, shapedirs.data());
  f.tensors["posedirs"] = Tensor::fromFloat({V, 3, kNumPoseFeatures}, posedirs.data());
  std::vector<int64_t> par(parents.begin(), parents.end());
  f.tensors["parents"] = Tensor::fromInt64({kNumJoints}, par.data());
  f.tensors["hands_mean"] = Tensor::fromFloat({45}, hands_mean.data());
  f.tensors["hands_components"] = Tensor::fromFloat({45, 45}, hands_components.data());
  std::vector<int64_t> tips(tip_ids.begin(), tip_ids.end());
  f.tensors["tip_ids"] = Tensor::fromInt64({5}, tips.data());
  if (!seal_loop.empty()) {
    std::vector<int64_t> loop(seal_loop.begin(), seal_loop.end());
    f.tensors["seal_loop"] = Tensor::fromInt64({int64_t(loop.size())}, loop.data());
  }
  f.metadata["format"] = "hvr.hand/1";
  f.metadata["name"] = name;
  f.metadata["license"] = license;
  f.metadata["side"] = sideName(side);
  f.metadata["units"] = "m";
  f.metadata["tip_order"] = "thumb,index,middle,ring,pinky";
  return f;
}

MatXf tensorToMatrix(const Tensor& t, int64_t rows, int64_t cols) {
  auto v = t.toFloat();
  if (int64_t(v.size()) != rows * cols)
    fail("tensor of shape ", shapeStr(t.shape), " is not a ", rows, " x ", cols, " matrix");
  return MatXf(Eigen::Map<MatXf>(v.data(), rows, cols));
}

MatX3i tensorToFaces(const Tensor& t, int64_t V, const std::string& what) {
  auto idx = t.toInt64();
  if (idx.size() % 3) fail(what, " has ", idx.size(), " entries, not a multiple of 3");
  MatX3i f(Eigen::Index(idx.size() / 3), 3);
  for (size_t i = 0; i < idx.size(); ++i) {
    if (idx[i] < 0 || idx[i] >= V)
      fail(what, " entry ", i, " is ", idx[i], ", expected a vertex id in [0, ", V, ")");
    f.data()[i] = int32_t(idx[i]);
  }
  return f;
}

HandModel HandModel::fromTensorFile(const TensorFile& f, const std::string& what) {
  HandModel m;
  const auto& vt = f.get("v_template", {-1, 3}, what);
  const int64_t V = vt.shape[0];
  const auto& fc = f.get("faces", {-1, 3}, what);
  const auto& sd = f.get("shapedirs", {V, 3, -1}, what);
  const int64_t B = sd.shape[2];
  auto toMat = tensorToMatrix;
  m.v_template = tensorToMatrix(vt, V, 3);
  m.faces = tensorToFaces(fc, V, what + ": 'faces'");
  m.weights = toMat(f.get("weights", {V, kNumJoints}, what), V, kNumJoints);
  m.J_regressor = toMat(f.get("J_regressor", {kNumJoints, V}, what), kNumJoints, V);
  m.shapedirs = toMat(sd, 3 * V, B);
  m.posedirs = toMat(f.get("posedirs", {V, 3, kNumPoseFeatures}, what), 3 * V, kNumPoseFeatures);
  auto par = f.get("parents", {kNumJoints}, what).toInt64();
  for (int j = 0; j < kNumJoints; ++j) m.parents[j] = int(par[j]);
  {
    auto hm = f.get("hands_mean", {45}, what).toFloat();
    m.hands_mean = Eigen::Map<Eigen::VectorXf>(hm.data(), 45);
  }
  m.hands_components = toMat(f.get("hands_components", {45, 45}, what), 45, 45);
  auto tips = f.get("tip_ids", {5}, what).toInt64();
  for (int t = 0; t < 5; ++t) m.tip_ids[t] = int(tips[t]);
  if (f.has("seal_loop")) {
    auto loop = f.get("seal_loop", {-1}, what).toInt64();
    m.seal_loop.assign(loop.begin(), loop.end());
  }
  m.name = f.meta("name");
  m.license = f.meta("license");
  std::string side = f.meta("side", "right");
  if (side != "right" && side != "left")
    fail(what, ": metadata 'side' is '", side, "', expected 'right' or 'left'");
  m.side = side == "right" ? Side::Right : Side::Left;
  m.validate();
  return m;
}

HandModel HandModel::load(const std::string& path) {
  return fromTensorFile(readSafetensors(path), path);
}
void HandModel::save(const std::string& path) const {
  validate();
  writeSafetensors(path, toTensorFile());
}

Mat3f rodrigues(const Vec3f& r, float eps) {
  Vec3f re = r + Vec3f::Constant(eps);
  float angle = re.norm();
  if (angle == 0.f) return Mat3f::Identity();
  Vec3f a = r / angle;
  Mat3f K;
  K << 0, -a.z(), a.y(), a.z(), 0, -a.x(), -a.y(), a.x(), 0;
  return Mat3f::Identity() + std::sin(angle) * K + (1.f - std::cos(angle)) * (K * K);
}

HandOutput forwardHand(const HandModel& m,
                       const Eigen::Matrix<float, 16, 3, Eigen::RowMajor>& fullPose,
                       const Eigen::VectorXf& betas, const Vec3f& transl) {
  const int V = m.numVertices();
  if (betas.size() != m.numBetas())
    fail("forward: betas has length ", betas.size(), ", the model has ", m.numBetas());
  // 1. shape blend shapes
  MatX3f vShaped = m.v_template;
  if (m.numBetas() > 0 && betas.cwiseAbs().maxCoeff() != 0.f) {
    Eigen::Map<Eigen::VectorXf> flat(vShaped.data(), 3 * V);
    flat += m.shapedirs * betas;
  }
  return forwardShaped(m, vShaped, fullPose, transl);
}

HandOutput forwardShaped(const HandModel& m, const MatX3f& vShapedIn,
                         const Eigen::Matrix<float, 16, 3, Eigen::RowMajor>& fullPose,
                         const Vec3f& transl) {
  const int V = m.numVertices();
  if (vShapedIn.rows() != V)
    fail("forward: shaped vertices have ", vShapedIn.rows(), " rows, the model has ", V);
  Eigen::VectorXf vs = Eigen::Map<const Eigen::VectorXf>(vShapedIn.data(), 3 * V);
  Eigen::Map<MatX3f> vShaped(vs.data(), V, 3);
  // 2. joints
  Eigen::Matrix<float, 16, 3, Eigen::RowMajor> J = m.J_regressor * vShaped;
  // 3. rotations, 4. pose blend shapes
  std::array<Mat3f, kNumJoints> R;
  Eigen::Matrix<float, kNumPoseFeatures, 1> feat;
  for (int k = 0; k < kNumJoints; ++k) {
    R[k] = rodrigues(fullPose.row(k).transpose());
    if (k > 0) {
      Mat3f d = R[k] - Mat3f::Identity();
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) feat[(k - 1) * 9 + i * 3 + j] = d(i, j);
    }
  }
  // Fixed row blocks on the threads (the same bytes for any thread count): the 135-column product
  // streams the whole posedirs matrix (30 MB on MANO-HD), so it is memory-bound.
  constexpr int kRows = 3 * 1024;
  if (feat.cwiseAbs().maxCoeff() != 0.f)
    tbb::parallel_for(0, int((3 * int64_t(V) + kRows - 1) / kRows), [&](int b) {
      const Eigen::Index r0 = Eigen::Index(b) * kRows,
                         n = std::min<Eigen::Index>(kRows, 3 * Eigen::Index(V) - r0);
      vs.segment(r0, n).noalias() += m.posedirs.middleRows(r0, n) * feat;
    });
  // 5. forward kinematics, chained on the skinning matrices: A_k = A_parent [R_k | J_k - R_k J_k]
  // (equal to G_k with the rest joint removed; exactly the identity for a zero pose).
  HandOutput out;
  for (int k = 0; k < kNumJoints; ++k) {
    Mat4f local = Mat4f::Identity();
    local.topLeftCorner<3, 3>() = R[k];
    const Vec3f j = J.row(k).transpose();
    local.topRightCorner<3, 1>() = j - R[k] * j;
    const int p = m.parents[k];
    out.skinning[k] = p < 0 ? local : Mat4f(out.skinning[p] * local);
    out.transforms[k] = out.skinning[k];
    out.transforms[k].topRightCorner<3, 1>() =
        out.skinning[k].topLeftCorner<3, 3>() * j + out.skinning[k].topRightCorner<3, 1>();
  }
  // 6. LBS in delta form: v + sum_k w_k (A_k - I) v, exact for the rest pose.
  out.vertices.resize(V, 3);
  std::array<Eigen::Matrix<float, 3, 4>, kNumJoints> D;
  for (int k = 0; k < kNumJoints; ++k) {
    D[k] = out.skinning[k].topRows<3>();
    D[k].leftCols<3>() -= Mat3f::Identity();
  }
  tbb::parallel_for(tbb::blocked_range<int>(0, V, 2048), [&](const tbb::blocked_range<int>& r) {
    for (int v = r.begin(); v < r.end(); ++v) {
      Eigen::Matrix<float, 3, 4> T = Eigen::Matrix<float, 3, 4>::Zero();
      for (int k = 0; k < kNumJoints; ++k) {
        float w = m.weights(v, k);
        if (w != 0.f) T += w * D[k];
      }
      Vec3f p = vShaped.row(v).transpose();
      out.vertices.row(v) = (p + T.leftCols<3>() * p + T.col(3) + transl).transpose();
    }
  });
  // 7. joints (posed) and tips
  for (int k = 0; k < kNumJoints; ++k)
    out.joints.row(k) = (out.transforms[k].topRightCorner<3, 1>() + transl).transpose();
  for (int t = 0; t < 5; ++t) out.joints.row(16 + t) = out.vertices.row(m.tip_ids[t]);
  for (int k = 0; k < kNumJoints; ++k) out.transforms[k].topRightCorner<3, 1>() += transl;
  return out;
}

std::vector<int> findBoundaryLoop(const MatX3i& faces, int numVertices) {
  std::map<std::pair<int, int>, int> count;
  for (Eigen::Index f = 0; f < faces.rows(); ++f)
    for (int e = 0; e < 3; ++e) {
      int a = faces(f, e), b = faces(f, (e + 1) % 3);
      count[{std::min(a, b), std::max(a, b)}]++;
    }
  // loop order: next[b] = a for a face edge a->b on the boundary
  std::unordered_map<int, int> next;
  for (Eigen::Index f = 0; f < faces.rows(); ++f)
    for (int e = 0; e < 3; ++e) {
      int a = faces(f, e), b = faces(f, (e + 1) % 3);
      if (count[{std::min(a, b), std::max(a, b)}] == 1) {
        if (next.count(b)) fail("mesh boundary is not a simple loop at vertex ", b);
        next[b] = a;
      }
    }
  if (next.empty()) return {};
  int start = numVertices;
  for (auto& [k, v] : next) start = std::min(start, k);
  std::vector<int> loop{start};
  for (int cur = next[start]; cur != start; cur = next[cur]) {
    if (!next.count(cur) || loop.size() > next.size())
      fail("mesh boundary is not a closed loop at vertex ", cur);
    loop.push_back(cur);
  }
  if (loop.size() != next.size())
    fail("mesh has ", next.size(), " boundary edges in more than one loop (the first has ",
         loop.size(), "), expected one wrist loop");
  return loop;
}

void sealMesh(const std::vector<int>& loop, MatX3f* vertices, MatX3i* faces) {
  if (loop.empty()) return;
  const Eigen::Index V = vertices->rows(), F = faces->rows();
  Vec3f c = Vec3f::Zero();
  for (int i : loop) c += vertices->row(i).transpose();
  c /= float(loop.size());
  vertices->conservativeResize(V + 1, 3);
  vertices->row(V) = c.transpose();
  const Eigen::Index L = Eigen::Index(loop.size());
  faces->conservativeResize(F + L, 3);
  for (Eigen::Index i = 0; i < L; ++i)
    faces->row(F + i) << loop[size_t((i + L - 1) % L)], loop[size_t(i)], int32_t(V);
}

}  // namespace hvr
