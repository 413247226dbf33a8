#include <gtest/gtest.h>

#include <map>
#include <set>

#include "core/hand/mano_hd.h"
#include "tests/common/synthetic.h"

using namespace hvr;

namespace {
std::map<std::pair<int, int>, int> edgeUse(const MatX3i& f) {
  std::map<std::pair<int, int>, int> e;
  for (Eigen::Index i = 0; i < f.rows(); ++i)
    for (int k = 0; k < 3; ++k) {
      int a = f(i, k), b = f(i, (k + 1) % 3);
      e[{std::min(a, b), std::max(a, b)}]++;
    }
  return e;
}
}  // namespace

TEST(ManoHD, DiskHasManoCounts) {
  MatX3f v;
  MatX3i f;
  test::makeDisk(&v, &f);
  EXPECT_EQ(v.rows(), 778);
  EXPECT_EQ(f.rows(), 1538);
  EXPECT_EQ(findBoundaryLoop(f, 778).size(), 16u);
}

TEST(ManoHD, TwoLevelsGiveManoHdCounts) {
  HandModel base = test::makeSyntheticHand(1);
  auto s1 = subdivideTopology(base.faces, 778);
  EXPECT_EQ(s1.edges.size(), 2315u);
  HandModel hd = buildManoHD(base, 2);
  EXPECT_EQ(hd.numVertices(), 12337);
  EXPECT_EQ(hd.faces.rows(), 24608);
  ASSERT_EQ(hd.seal_loop.size(), 64u);
  MatX3f v = hd.v_template;
  MatX3i f = hd.faces;
  sealMesh(hd.seal_loop, &v, &f);
  EXPECT_EQ(v.rows(), 12338);
  EXPECT_EQ(f.rows(), 24672);
  // Closed: every edge shared by exactly two faces, Euler characteristic 2, consistent orientation.
  auto e = edgeUse(f);
  for (auto& [k, n] : e) ASSERT_EQ(n, 2) << "edge " << k.first << "-" << k.second;
  EXPECT_EQ(v.rows() - Eigen::Index(e.size()) + f.rows(), 2);
  std::set<std::pair<int, int>> directed;
  for (Eigen::Index i = 0; i < f.rows(); ++i)
    for (int k = 0; k < 3; ++k)
      EXPECT_TRUE(directed.insert({f(i, k), f(i, (k + 1) % 3)}).second) << "inconsistent winding";
}

TEST(ManoHD, AttributesAreEndpointAverages) {
  HandModel base = test::makeSyntheticHand(2);
  auto s = subdivideTopology(base.faces, 778);
  HandModel hd1 = buildManoHD(base, 1, /*smooth=*/false);
  ASSERT_EQ(hd1.numVertices(), 778 + int(s.edges.size()));
  // Face split order of the reference: (a,ab,ca), (ab,b,bc), (ca,ab,bc), (ca,bc,c).
  int a = base.faces(0, 0), b = base.faces(0, 1), c = base.faces(0, 2);
  EXPECT_EQ(hd1.faces(0, 0), a);
  EXPECT_EQ(hd1.faces(1, 1), b);
  EXPECT_EQ(hd1.faces(3, 2), c);
  EXPECT_EQ(hd1.faces(0, 1), 778);  // first edge of the first face is new vertex 0
  for (size_t e = 0; e < s.edges.size(); e += 37) {
    auto [p, q] = s.edges[e];
    Eigen::Index n = Eigen::Index(778 + e);
    EXPECT_TRUE(
        hd1.v_template.row(n).isApprox(0.5f * (base.v_template.row(p) + base.v_template.row(q))));
    EXPECT_TRUE(hd1.weights.row(n).isApprox(0.5f * (base.weights.row(p) + base.weights.row(q))));
    EXPECT_TRUE(hd1.shapedirs.middleRows(3 * n, 3).isApprox(
        0.5f * (base.shapedirs.middleRows(3 * p, 3) + base.shapedirs.middleRows(3 * q, 3))));
    EXPECT_TRUE(hd1.posedirs.middleRows(3 * n, 3).isApprox(
        0.5f * (base.posedirs.middleRows(3 * p, 3) + base.posedirs.middleRows(3 * q, 3))));
    EXPECT_EQ(hd1.J_regressor.col(n).cwiseAbs().maxCoeff(), 0.f);
  }
  EXPECT_TRUE(hd1.J_regressor.leftCols(778).isApprox(base.J_regressor));
}

TEST(ManoHD, SmoothingIsOneUmbrellaStep) {
  HandModel base = test::makeSyntheticHand(3);
  HandModel raw = buildManoHD(base, 2, false), hd = buildManoHD(base, 2, true);
  // Vertex 0 (the disk centre) has the 16-fan neighbours at level 0; check against a direct
  // one-ring mean.
  std::set<int> ring;
  for (Eigen::Index i = 0; i < raw.faces.rows(); ++i)
    for (int k = 0; k < 3; ++k)
      if (raw.faces(i, k) == 100) {
        ring.insert(raw.faces(i, (k + 1) % 3));
        ring.insert(raw.faces(i, (k + 2) % 3));
      }
  Eigen::RowVector3f s = raw.v_template.row(100);
  for (int n : ring) s += raw.v_template.row(n);
  EXPECT_TRUE(hd.v_template.row(100).isApprox(s / float(ring.size() + 1), 1e-6f));
  EXPECT_TRUE(hd.weights.isApprox(raw.weights));  // weights and blend shapes are not smoothed
}
