#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <random>

#include <nlohmann/json.hpp>

#include "core/base/error.h"
#include "core/hand/hand_model.h"
#include "core/hand/pose.h"
#include "tests/common/synthetic.h"

using namespace hvr;
using Pose16 = Eigen::Matrix<float, 16, 3, Eigen::RowMajor>;

TEST(HandModel, RestPoseZeroBetasReturnsTemplateExactly) {
  HandModel m = test::makeSyntheticHand(3);
  HandOutput o = forwardHand(m, Pose16::Zero(), Eigen::VectorXf::Zero(m.numBetas()), Vec3f::Zero());
  ASSERT_EQ(o.vertices.rows(), m.v_template.rows());
  EXPECT_TRUE((o.vertices.array() == m.v_template.array()).all());
  MatX3f J = m.J_regressor * m.v_template;
  EXPECT_LT((o.joints.topRows(16) - J).cwiseAbs().maxCoeff(), 1e-7f);
}

TEST(HandModel, RodriguesMatchesEigenAngleAxis) {
  std::mt19937 rng(5);
  std::normal_distribution<float> N(0.f, 1.f);
  for (int i = 0; i < 200; ++i) {
    Vec3f r(N(rng), N(rng), N(rng));
    if (i % 3 == 0) r *= 0.01f;
    Mat3f ref = Eigen::AngleAxisf(r.norm(), r.normalized()).toRotationMatrix();
    EXPECT_LT((rodrigues(r, 0.f) - ref).cwiseAbs().maxCoeff(), 2e-6f) << r.transpose();
    // The reference's +1e-8 changes the result by far less than float precision at these angles.
    EXPECT_LT((rodrigues(r) - ref).cwiseAbs().maxCoeff(), 2e-6f);
  }
  EXPECT_TRUE(rodrigues(Vec3f::Zero()).isIdentity(0.f));
}

TEST(HandModel, RootRotationMovesEveryVertexRigidly) {
  HandModel m = test::makeSyntheticHand(4);
  Pose16 P = Pose16::Zero();
  P.row(0) << 0.3f, -1.1f, 0.7f;
  Vec3f transl(0.01f, -0.02f, 0.5f);
  HandOutput o = forwardHand(m, P, Eigen::VectorXf::Zero(m.numBetas()), transl);
  Mat3f R =
      Eigen::AngleAxisf(P.row(0).norm(), P.row(0).transpose().normalized()).toRotationMatrix();
  Vec3f J0 = (m.J_regressor.row(0) * m.v_template).transpose();
  for (Eigen::Index v = 0; v < m.v_template.rows(); ++v) {
    Vec3f expect = R * (Vec3f(m.v_template.row(v)) - J0) + J0 + transl;
    ASSERT_LT((Vec3f(o.vertices.row(v)) - expect).norm(), 2e-6f) << "vertex " << v;
  }
}

TEST(HandModel, SingleBoneRotationMovesOnlyItsSubtree) {
  HandModel m = test::makeSyntheticHand(6, /*poseBlendShapes=*/false);
  for (int bone : {1, 5, 13}) {
    Pose16 P = Pose16::Zero();
    P.row(bone) << 0.2f, 0.5f, -0.4f;
    HandOutput o = forwardHand(m, P, Eigen::VectorXf::Zero(m.numBetas()), Vec3f::Zero());
    std::vector<bool> sub(kNumJoints, false);
    sub[size_t(bone)] = true;
    for (int j = 1; j < kNumJoints; ++j)
      if (sub[size_t(kManoParents[size_t(j)])]) sub[size_t(j)] = true;
    int moved = 0;
    for (Eigen::Index v = 0; v < m.v_template.rows(); ++v) {
      float w = 0;
      for (int j = 0; j < kNumJoints; ++j)
        if (sub[size_t(j)]) w += m.weights(v, j);
      bool same = (o.vertices.row(v).array() == m.v_template.row(v).array()).all();
      if (w == 0.f)
        EXPECT_TRUE(same) << "bone " << bone << " moved vertex " << v << " outside its subtree";
      else
        moved += !same;
    }
    EXPECT_GT(moved, 0);
  }
}

TEST(HandModel, ShapeBlendShapesAndPoseBlendShapes) {
  HandModel m = test::makeSyntheticHand(8);
  Eigen::VectorXf b = Eigen::VectorXf::Zero(m.numBetas());
  b[2] = 1.5f;
  HandOutput o = forwardHand(m, Pose16::Zero(), b, Vec3f::Zero());
  for (Eigen::Index v = 0; v < m.v_template.rows(); v += 97)
    for (int c = 0; c < 3; ++c)
      EXPECT_NEAR(o.vertices(v, c), m.v_template(v, c) + 1.5f * m.shapedirs(3 * v + c, 2), 1e-6f);
  // Pose blend shapes: with a rotation on joint 2 only, feature block 1 is R - I.
  Pose16 P = Pose16::Zero();
  P.row(2) << 0.f, 0.f, 0.6f;
  HandModel m0 = m;
  m0.weights.setZero();
  m0.weights.col(0).setOnes();  // all on the root: LBS is the identity, only blend shapes act
  HandOutput o2 = forwardHand(m0, P, Eigen::VectorXf::Zero(m.numBetas()), Vec3f::Zero());
  Mat3f D = rodrigues(Vec3f(0, 0, 0.6f)) - Mat3f::Identity();
  for (Eigen::Index v = 0; v < m.v_template.rows(); v += 101)
    for (int c = 0; c < 3; ++c) {
      float d = 0;
      for (int i = 0; i < 9; ++i) d += m.posedirs(3 * v + c, 9 + i) * D(i / 3, i % 3);
      EXPECT_NEAR(o2.vertices(v, c), m.v_template(v, c) + d, 1e-6f);
    }
}

TEST(HandModel, ValidationNamesTheArray) {
  HandModel m = test::makeSyntheticHand(2);
  HandModel bad = m;
  bad.weights(7, 3) += 0.5f;
  try {
    bad.validate();
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("'weights' row 7"), std::string::npos) << e.what();
  }
  bad = m;
  bad.J_regressor.resize(15, m.numVertices());
  EXPECT_THROW(bad.validate(), Error);
  try {
    bad.validate();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("'J_regressor' has shape (15, 778), expected (16, 778)"),
              std::string::npos)
        << e.what();
  }
  bad = m;
  bad.v_template(3, 1) = std::nanf("");
  EXPECT_THROW(bad.validate(), Error);
  bad = m;
  bad.parents[5] = 9;
  EXPECT_THROW(bad.validate(), Error);
}

TEST(HandPose, RejectsBadInputWithFieldName) {
  auto expectMsg = [](const std::string& json, const std::string& needle) {
    try {
      HandPose::fromJson(json);
      FAIL() << json;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expectMsg(R"({"hand_pose": [1, 2, 3]})", "'hand_pose' has length 3, expected 45");
  expectMsg(R"({"global_orient": [0, 1]})", "'global_orient' has length 2, expected 3");
  expectMsg(R"({"global_orient": [0, 1, "x"]})", "'global_orient'[2]");
  expectMsg(R"({"convention": "weird"})", "'convention'");
  expectMsg(R"({"hand_pose": 5})", "'hand_pose' must be an array");
  expectMsg(R"({"bogus": 1})", "unknown field 'bogus'");
  HandPose p;
  p.hand.assign(45, 0.f);
  p.hand[7] = std::numeric_limits<float>::infinity();
  try {
    p.validate();
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("'hand_pose'[7]"), std::string::npos);
  }
}

TEST(HandPose, ConventionsAndPca) {
  HandModel m = test::makeSyntheticHand(2);
  HandPose p = HandPose::fromJson(R"({"convention": "mean"})");
  auto P = p.fullPose(m);
  for (int j = 0; j < 15; ++j)
    for (int c = 0; c < 3; ++c) EXPECT_FLOAT_EQ(P(j + 1, c), m.hands_mean[3 * j + c]);
  HandPose q = HandPose::fromJson(R"({"pca": [0.5, -1.0]})");
  auto Q = q.fullPose(m);
  for (int i = 0; i < 45; ++i)
    EXPECT_NEAR(Q(1 + i / 3, i % 3),
                0.5f * m.hands_components(0, i) - 1.0f * m.hands_components(1, i), 1e-6f);
}

// A left pose on a right model (the mesh preview's path for "side": "left") equals the same pose on
// the right model's mirror image - a left MANO-shaped model: template, shape directions, hands_mean
// and PCA basis mirrored, faces rewound - for flat and mean-relative axis-angles and for PCA
// coefficients.
TEST(HandPose, LeftPoseOnARightModelMatchesTheMirroredModel) {
  const HandModel R = test::makeSyntheticHand(3, /*poseBlendShapes=*/false);
  HandModel L = R;
  L.side = Side::Left;
  L.v_template.col(0) *= -1.f;
  L.faces.col(1).swap(L.faces.col(2));
  for (int v = 0; v < R.numVertices(); ++v) L.shapedirs.row(3 * v) *= -1.f;
  L.hands_mean =
      R.hands_mean.size() == 45 ? R.hands_mean : Eigen::VectorXf::LinSpaced(45, -0.2f, 0.3f);
  HandModel R2 = R;
  R2.hands_mean = L.hands_mean;
  if (R2.hands_components.rows() != 45) R2.hands_components = Eigen::MatrixXf::Identity(45, 45);
  L.hands_components = R2.hands_components;
  for (int i = 0; i < 45; ++i)
    if (i % 3 != 0) {
      L.hands_mean[i] = -L.hands_mean[i];
      L.hands_components.col(i) *= -1.f;
    }
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-0.4f, 0.4f);
  for (int kind = 0; kind < 3; ++kind) {  // flat axis-angles, mean-relative axis-angles, PCA
    HandPose p;
    p.side = Side::Left;
    p.global_orient = Vec3f(u(rng), u(rng), u(rng));
    p.transl = Vec3f(0.03f, -0.01f, 0.02f);
    p.betas = {0.5f, -0.3f};
    p.convention = kind == 0 ? PoseConvention::FlatRelative : PoseConvention::MeanRelative;
    if (kind < 2)
      for (int i = 0; i < 45; ++i) p.hand.push_back(u(rng));
    else
      for (int i = 0; i < 6; ++i) p.pca.push_back(2.f * u(rng));
    MatX3i fr, fl;
    bool mr = false, ml = true;
    const MatX3f vr = posedHandMesh(R2, p, &fr, &mr), vl = posedHandMesh(L, p, &fl, &ml);
    EXPECT_TRUE(mr);
    EXPECT_FALSE(ml);
    ASSERT_EQ(vr.rows(), vl.rows());
    EXPECT_LT((vr - vl).cwiseAbs().maxCoeff(), 2e-6f) << "pose kind " << kind;
    EXPECT_TRUE(fr.topRows(L.faces.rows()) == L.faces) << "the faces rewound";
  }
}

// Poses as smplx's MANO layer writes them: hand_pose as (15, 3) rows, tensors batched [[...]] of
// one, flat_hand_mean for the convention; a batch of more is refused, and so are what an avatar
// cannot take (non-zero betas, the mean convention) with the reason.
TEST(HandPose, SmplxLayoutsAreTheSamePose) {
  std::vector<float> h(45);
  for (int i = 0; i < 45; ++i) h[size_t(i)] = 0.01f * float(i) - 0.2f;
  nlohmann::json flat = {
      {"hand_pose", h}, {"global_orient", {0.1, 0.2, 0.3}}, {"transl", {0.01, 0.02, 0.5}}};
  nlohmann::json rows = flat, batched = flat;
  rows["hand_pose"] = nlohmann::json::array();
  for (int j = 0; j < 15; ++j)
    rows["hand_pose"].push_back({h[size_t(3 * j)], h[size_t(3 * j + 1)], h[size_t(3 * j + 2)]});
  batched["hand_pose"] = {rows["hand_pose"]};
  batched["global_orient"] = {flat["global_orient"]};
  batched["transl"] = {flat["transl"]};
  batched["betas"] = {{0, 0}};
  batched["flat_hand_mean"] = true;
  const HandPose a = HandPose::fromJson(flat.dump()), b = HandPose::fromJson(rows.dump()),
                 c = HandPose::fromJson(batched.dump());
  EXPECT_EQ(a.hand, b.hand);
  EXPECT_EQ(a.hand, c.hand);
  EXPECT_EQ(a.global_orient, c.global_orient);
  EXPECT_EQ(a.transl, c.transl);
  EXPECT_EQ(c.convention, PoseConvention::FlatRelative);
  EXPECT_EQ(HandPose::fromJson(R"({"flat_hand_mean": false})").convention,
            PoseConvention::MeanRelative);
  auto expectMsg = [](const std::string& json, const std::string& needle, bool forAvatar = false) {
    try {
      HandPose p = HandPose::fromJson(json);
      if (forAvatar) p.checkForAvatar();
      FAIL() << json;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  expectMsg(R"({"global_orient": [[0, 0, 0], [0, 0, 0]]})", "a batch of 2 poses");
  expectMsg(R"({"hand_pose": [[0, 0, 0], [0, 0, 0]]})", "expected 45 numbers or 15 rows of 3");
  expectMsg(R"({"flat_hand_mean": true, "convention": "mean"})", "give one of them");
  expectMsg(R"({"flat_hand_mean": 1})", "expected true or false");
  expectMsg(R"({"betas": [0.5]})", "betas shape the mesh preview", true);
  expectMsg(R"({"flat_hand_mean": false})", "stores no hands_mean", true);
  HandPose::fromJson(R"({"betas": [0, 0, 0]})").checkForAvatar();  // zeros say nothing: accepted
}
