#include "tests/common/synthetic.h"

#include <cmath>
#include <random>

namespace hvr::test {

void makeDisk(MatX3f* v, MatX3i* f, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> U(0.f, 1.f);
  std::vector<Vec3f> pts;
  std::vector<std::array<int, 3>> tris;
  pts.push_back(Vec3f::Zero());
  for (int i = 0; i < 16; ++i) {
    float a = 6.2831853f * float(i) / 16.f;
    pts.emplace_back(0.05f * std::cos(a), 0.05f * std::sin(a), 0.f);
  }
  for (int i = 0; i < 16; ++i) tris.push_back({0, 1 + i, 1 + (i + 1) % 16});
  while (pts.size() < 778) {
    size_t t = size_t(rng() % tris.size());
    auto [a, b, c] = tris[t];
    float r1 = 0.2f + 0.6f * U(rng), r2 = 0.2f + 0.6f * (1.f - r1) * U(rng);
    Vec3f p = (1 - r1 - r2) * pts[size_t(a)] + r1 * pts[size_t(b)] + r2 * pts[size_t(c)];
    p.z() = 0.01f * std::sin(40.f * p.x()) * std::cos(30.f * p.y());
    int n = int(pts.size());
    pts.push_back(p);
    tris[t] = {a, b, n};
    tris.push_back({b, c, n});
    tris.push_back({c, a, n});
  }
  v->resize(Eigen::Index(pts.size()), 3);
  for (size_t i = 0; i < pts.size(); ++i) v->row(Eigen::Index(i)) = pts[i].transpose();
  f->resize(Eigen::Index(tris.size()), 3);
  for (size_t i = 0; i < tris.size(); ++i)
    f->row(Eigen::Index(i)) << tris[i][0], tris[i][1], tris[i][2];
}

HandModel makeSyntheticHand(uint32_t seed, bool poseBlendShapes, int betas) {
  HandModel m;
  makeDisk(&m.v_template, &m.faces, seed);
  const Eigen::Index V = m.v_template.rows();
  std::mt19937 rng(seed * 7919u + 3u);
  std::uniform_real_distribution<float> U(0.f, 1.f);
  std::normal_distribution<float> N(0.f, 1.f);
  // Bone of a vertex from its angle / radius so that parts are spatially coherent.
  m.weights = MatXf::Zero(V, kNumJoints);
  for (Eigen::Index v = 0; v < V; ++v) {
    Vec3f p = m.v_template.row(v);
    float r = p.head<2>().norm() / 0.05f;
    int finger = int(std::floor((std::atan2(p.y(), p.x()) + 3.1415927f) / 6.2831853f * 5.f)) % 5;
    int seg = r < 0.35f ? -1 : std::min(2, int((r - 0.35f) / 0.22f));
    int bone = seg < 0 ? 0 : 1 + finger * 3 + seg;
    m.weights(v, bone) = 1.f;
    if (U(rng) < 0.5f) {
      int other = kManoParents[size_t(bone)] < 0 ? 1 : kManoParents[size_t(bone)];
      float w = 0.4f * U(rng);
      m.weights(v, bone) -= w;
      m.weights(v, other) += w;
    }
  }
  m.J_regressor = MatXf::Zero(kNumJoints, V);
  for (int j = 0; j < kNumJoints; ++j) {
    float s = 0;
    for (int k = 0; k < 6; ++k) {
      Eigen::Index v = 0;
      for (int tries = 0; tries < 1000; ++tries) {
        v = Eigen::Index(rng() % uint32_t(V));
        if (m.weights(v, j) > 0.5f) break;
      }
      float w = 0.5f + U(rng);
      m.J_regressor(j, v) += w;
      s += w;
    }
    m.J_regressor.row(j) /= s;
  }
  m.shapedirs = MatXf(3 * V, betas);
  for (Eigen::Index i = 0; i < m.shapedirs.size(); ++i) m.shapedirs.data()[i] = 0.002f * N(rng);
  m.posedirs = MatXf::Zero(3 * V, kNumPoseFeatures);
  if (poseBlendShapes)
    for (Eigen::Index i = 0; i < m.posedirs.size(); ++i) m.posedirs.data()[i] = 0.001f * N(rng);
  m.hands_mean = Eigen::VectorXf(45);
  for (int i = 0; i < 45; ++i) m.hands_mean[i] = 0.1f * N(rng);
  m.hands_components = MatXf(45, 45);
  for (Eigen::Index i = 0; i < m.hands_components.size(); ++i)
    m.hands_components.data()[i] = 0.2f * N(rng);
  m.tip_ids = {10, 20, 30, 40, 50};
  m.name = "synthetic-disk";
  m.license = "synthetic test data";
  m.seal_loop = findBoundaryLoop(m.faces, int(V));
  m.validate();
  return m;
}

}  // namespace hvr::test
