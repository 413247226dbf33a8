#include <gtest/gtest.h>

#include <random>

#include "core/hand/hand_model.h"
#include "core/hand/mano_hd.h"
#include "core/render/mesh_render.h"

using namespace hvr;

namespace {
// Ray-parity inside test (majority over 5 random directions), brute force over the triangles.
bool inside(const MatX3f& V, const MatX3i& F, const Vec3f& p) {
  std::mt19937 rng(11);
  std::normal_distribution<float> N(0.f, 1.f);
  int votes = 0;
  for (int r = 0; r < 5; ++r) {
    Vec3f d(N(rng), N(rng), N(rng));
    d.normalize();
    int hits = 0;
    for (Eigen::Index f = 0; f < F.rows(); ++f) {
      Vec3f a = V.row(F(f, 0)), b = V.row(F(f, 1)), c = V.row(F(f, 2));
      Vec3f e1 = b - a, e2 = c - a, pv = d.cross(e2);
      float det = e1.dot(pv);
      if (std::abs(det) < 1e-12f) continue;
      Vec3f tv = p - a;
      float u = tv.dot(pv) / det;
      if (u < 0 || u > 1) continue;
      Vec3f qv = tv.cross(e1);
      float v = d.dot(qv) / det;
      if (v < 0 || u + v > 1) continue;
      if (e2.dot(qv) / det > 0) ++hits;
    }
    votes += hits % 2;
  }
  return votes >= 3;
}
}  // namespace

class DefaultHand : public ::testing::TestWithParam<const char*> {};

TEST_P(DefaultHand, LoadsWithSixteenPartsAndJointsInside) {
  HandModel m = HandModel::load(std::string(HVR_SOURCE_DIR) + "/assets/hands/" + GetParam());
  EXPECT_EQ(m.numVertices(), 1159);
  EXPECT_EQ(m.faces.rows(), 2314);
  EXPECT_EQ(m.numBetas(), 10);
  EXPECT_TRUE(m.seal_loop.empty());  // the WebXR hand is closed
  EXPECT_NE(m.license.find("MIT"), std::string::npos);
  auto bones = argmaxBones(m.weights);
  std::vector<int> count(kNumJoints, 0);
  for (auto b : bones) count[b]++;
  for (int k = 0; k < kNumJoints; ++k)
    EXPECT_GT(count[size_t(k)], 0) << "part " << kJointNames[k] << " is empty";
  MatX3f J = m.J_regressor * m.v_template;
  for (int k = 0; k < kNumJoints; ++k)
    EXPECT_TRUE(inside(m.v_template, m.faces, J.row(k).transpose())) << kJointNames[k];
  // Joints follow shape changes: overall size (beta 0) scales joint offsets from the wrist by 1.1
  // per unit.
  Eigen::VectorXf b = Eigen::VectorXf::Zero(10);
  b[0] = 1.f;
  HandOutput o =
      forwardHand(m, Eigen::Matrix<float, 16, 3, Eigen::RowMajor>::Zero(), b, Vec3f::Zero());
  for (int k = 1; k < kNumJoints; ++k)
    EXPECT_LT((Vec3f(o.joints.row(k) - o.joints.row(0)) - 1.1f * Vec3f(J.row(k) - J.row(0))).norm(),
              1e-5f);
  // The HD version is closed too and keeps the counts of 2 subdivisions.
  HandModel hd = buildManoHD(m, 2);
  EXPECT_EQ(hd.faces.rows(), 2314 * 16);
}

INSTANTIATE_TEST_SUITE_P(Assets, DefaultHand,
                         ::testing::Values("webxr_right.hand.safetensors",
                                           "webxr_left.hand.safetensors"));
