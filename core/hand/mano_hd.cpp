#include "core/hand/mano_hd.h"

#include <algorithm>
#include <unordered_map>

#include "core/base/error.h"

namespace hvr {

SubdivisionResult subdivideTopology(const MatX3i& faces, int V) {
  SubdivisionResult r;
  std::unordered_map<uint64_t, int> edgeId;
  edgeId.reserve(size_t(faces.rows()) * 2);
  auto mid = [&](int a, int b) {
    uint64_t key = uint64_t(std::min(a, b)) << 32 | uint32_t(std::max(a, b));
    auto [it, inserted] = edgeId.emplace(key, int(r.edges.size()));
    if (inserted) r.edges.push_back({a, b});
    return V + it->second;
  };
  // Edges are numbered over all faces first (face order, edges (0,1), (1,2), (2,0)).
  std::vector<std::array<int, 3>> mids(static_cast<size_t>(faces.rows()));
  for (Eigen::Index f = 0; f < faces.rows(); ++f) {
    int a = faces(f, 0), b = faces(f, 1), c = faces(f, 2);
    mids[size_t(f)] = {mid(a, b), mid(b, c), mid(c, a)};
  }
  r.faces.resize(faces.rows() * 4, 3);
  for (Eigen::Index f = 0; f < faces.rows(); ++f) {
    int a = faces(f, 0), b = faces(f, 1), c = faces(f, 2);
    auto [ab, bc, ca] = mids[size_t(f)];
    r.faces.row(4 * f + 0) << a, ab, ca;
    r.faces.row(4 * f + 1) << ab, b, bc;
    r.faces.row(4 * f + 2) << ca, ab, bc;
    r.faces.row(4 * f + 3) << ca, bc, c;
  }
  return r;
}

MatX3f umbrellaSmooth(const MatX3f& v, const MatX3i& faces) {
  const Eigen::Index V = v.rows();
  std::vector<std::vector<int>> ring(static_cast<size_t>(V));
  for (Eigen::Index f = 0; f < faces.rows(); ++f)
    for (int e = 0; e < 3; ++e) {
      int a = faces(f, e), b = faces(f, (e + 1) % 3);
      ring[size_t(a)].push_back(b);
      ring[size_t(b)].push_back(a);
    }
  MatX3f out(V, 3);
  for (Eigen::Index i = 0; i < V; ++i) {
    auto& r = ring[size_t(i)];
    std::sort(r.begin(), r.end());
    r.erase(std::unique(r.begin(), r.end()), r.end());
    Eigen::RowVector3f s = v.row(i);
    for (int n : r) s += v.row(n);
    out.row(i) = s / float(r.size() + 1);
  }
  return out;
}

HandModel buildManoHD(const HandModel& base, int levels, bool smooth) {
  base.validate();
  HandModel m = base;
  for (int level = 0; level < levels; ++level) {
    const int V = m.numVertices();
    SubdivisionResult s = subdivideTopology(m.faces, V);
    const int E = int(s.edges.size()), NV = V + E;
    MatX3f vt(NV, 3);
    MatXf w(NV, kNumJoints), sd(3 * NV, m.shapedirs.cols()), pd(3 * NV, kNumPoseFeatures);
    vt.topRows(V) = m.v_template;
    w.topRows(V) = m.weights;
    sd.topRows(3 * V) = m.shapedirs;
    pd.topRows(3 * V) = m.posedirs;
    for (int e = 0; e < E; ++e) {
      auto [a, b] = s.edges[size_t(e)];
      vt.row(V + e) = 0.5f * (m.v_template.row(a) + m.v_template.row(b));
      w.row(V + e) = 0.5f * (m.weights.row(a) + m.weights.row(b));
      sd.middleRows(3 * (V + e), 3) =
          0.5f * (m.shapedirs.middleRows(3 * a, 3) + m.shapedirs.middleRows(3 * b, 3));
      pd.middleRows(3 * (V + e), 3) =
          0.5f * (m.posedirs.middleRows(3 * a, 3) + m.posedirs.middleRows(3 * b, 3));
    }
    MatXf jr = MatXf::Zero(kNumJoints, NV);
    jr.leftCols(V) = m.J_regressor;
    m.v_template = std::move(vt);
    m.weights = std::move(w);
    m.shapedirs = std::move(sd);
    m.posedirs = std::move(pd);
    m.J_regressor = std::move(jr);
    m.faces = std::move(s.faces);
  }
  if (smooth && levels > 0) m.v_template = umbrellaSmooth(m.v_template, m.faces);
  m.seal_loop = findBoundaryLoop(m.faces, m.numVertices());
  m.name = base.name + (levels > 0 ? "-hd" + std::to_string(levels) : "");
  m.validate();
  return m;
}

}  // namespace hvr
