// InterHand2.6M input on a small synthetic fixture in that schema (written here; random numbers).
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>

#include "core/base/error.h"
#include "core/data/interhand.h"
#include "tests/common/synthetic.h"

using namespace hvr;

TEST(InterHand, ReferenceConventions) {
  const auto dir =
      std::filesystem::temp_directory_path() / ("hvr-ih-" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  HandModel mano = test::makeSyntheticHand(4);
  Mat3f camrot = Eigen::AngleAxisf(0.4f, Vec3f(0.2f, 1.f, -0.3f).normalized()).toRotationMatrix();
  const Vec3f campos(120.f, -40.f, -900.f);  // mm
  nlohmann::json data = {{"images", nlohmann::json::array()},
                         {"annotations", nlohmann::json::array()}};
  nlohmann::json cams, j3d, annot;
  std::vector<std::vector<float>> poses;
  for (int i = 0; i < 4; ++i) {
    nlohmann::json im = {{"id", 10 + i},
                         {"file_name", "Capture0/ROM03_RT_No_Occlusion/cam400262/image" +
                                           std::to_string(1000 + i) + ".jpg"},
                         {"width", 334},
                         {"height", 512},
                         {"capture", 0},
                         {"camera", "400262"},
                         {"frame_idx", 1000 + i}};
    data["images"].push_back(im);
    data["annotations"].push_back({{"image_id", 10 + i},
                                   {"bbox", {100.0 + i, 150.0, 120.0, 90.0 + 5 * i}},
                                   {"hand_type", i == 2 ? "left" : "right"},
                                   {"joint_valid", std::vector<int>(42, 1)}});
    std::vector<float> pose(48);
    for (int k = 0; k < 48; ++k) pose[size_t(k)] = 0.1f * std::sin(float(k * 7 + i));
    poses.push_back(pose);
    std::vector<std::vector<float>> wc(42, std::vector<float>{0, 0, 0});
    wc[20] = {10.f + i, -20.f, 30.f};  // right wrist, mm (world)
    j3d["0"][std::to_string(1000 + i)] = {{"world_coord", wc},
                                          {"joint_valid", std::vector<int>(42, 1)}};
    annot["0"][std::to_string(1000 + i)] =
        i == 3
            ? nlohmann::json{{"right", nullptr}, {"left", nullptr}}
            : nlohmann::json{{"right",
                              {{"pose", pose},
                               {"shape", std::vector<float>{0.5f, -0.2f, 0, 0, 0, 0, 0, 0, 0, 0}},
                               {"trans", {0, 0, 0}}}},
                             {"left", nullptr}};
  }
  std::vector<std::vector<float>> cr(3, std::vector<float>(3));
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) cr[size_t(r)][size_t(c)] = camrot(r, c);
  cams["0"] = {{"campos", {{"400262", {campos.x(), campos.y(), campos.z()}}}},
               {"camrot", {{"400262", cr}}},
               {"focal", {{"400262", {1200.f, 1190.f}}}},
               {"princpt", {{"400262", {167.f, 256.f}}}}};
  auto write = [&](const char* n, const nlohmann::json& j) {
    std::ofstream((dir / (std::string("InterHand2.6M_test_") + n)).string()) << j.dump();
  };
  write("data.json", data);
  write("camera.json", cams);
  write("joint_3d.json", j3d);
  write("MANO_NeuralAnnot.json", annot);

  InterHandOptions o;
  o.annotations = dir.string();
  o.subject = "Capture0/ROM03_RT_No_Occlusion/";
  auto frames = loadInterHand(o, mano);
  ASSERT_EQ(frames.size(), 2u) << "the left hand and the frame without MANO parameters are skipped";
  for (size_t n = 0; n < frames.size(); ++n) {
    const InterHandFrame& f = frames[n];
    const int i = n == 0 ? 0 : 1;
    const auto& pose = poses[size_t(i)];
    for (int k = 0; k < 45; ++k)
      EXPECT_EQ(f.input.pose45[k], pose[size_t(3 + k)] + mano.hands_mean[k]) << "hands_mean added";
    Mat3f want = camrot * rodrigues(Vec3f(pose[0], pose[1], pose[2]), 0.f);
    EXPECT_LT((rodrigues(f.input.root, 0.f) - want).cwiseAbs().maxCoeff(), 1e-5f)
        << "root rotated into the camera";
    // Th maps the network-frame wrist onto InterHand's wrist in the camera (dm).
    Eigen::Matrix<float, 16, 3, Eigen::RowMajor> P;
    P.row(0) = f.input.root.transpose();
    for (int j = 0; j < 15; ++j)
      P.row(j + 1) << f.input.pose45[3 * j], f.input.pose45[3 * j + 1], f.input.pose45[3 * j + 2];
    Eigen::VectorXf b = Eigen::VectorXf::Zero(10);
    b[0] = 0.5f;
    b[1] = -0.2f;
    HandOutput ho = forwardHand(mano, P, b, Vec3f::Zero());
    const Vec3f wristN = (Vec3f(ho.joints.row(0)) - Vec3f(ho.joints.row(4))) * 10.f;
    const Vec3f wristCam = camrot * (Vec3f(10.f + float(i), -20.f, 30.f) - campos) * 0.01f;
    EXPECT_LT((wristN + f.params.Th - wristCam).norm(), 1e-4f);
    // Crop: the wrist projects where the full-image camera puts it, mapped by the square 1.3x crop.
    const float u = 1200.f * wristCam.x() / wristCam.z() + 167.f,
                v = 1190.f * wristCam.y() / wristCam.z() + 256.f;
    const float x1 = 100.f + float(i), y1 = 150.f, x2 = x1 + 119.f, y2 = y1 + 89.f + 5.f * float(i);
    const float side = std::max(x2 - x1, y2 - y1), s = 256.f / (1.3f * side);
    const Vec3f pc = f.params.cam.K * wristCam;
    EXPECT_NEAR(pc.x() / pc.z(), s * (u - 0.5f * (x1 + x2)) + 128.f, 2e-3f);
    EXPECT_NEAR(pc.y() / pc.z(), s * (v - 0.5f * (y1 + y2)) + 128.f, 2e-3f);
    EXPECT_EQ(f.params.cam.width, 256);
    // The ray box holds the posed original hand (+Th) with the 0.01 offset.
    for (Eigen::Index k = 0; k < ho.vertices.rows(); ++k) {
      const Vec3f p = (Vec3f(ho.vertices.row(k)) - Vec3f(ho.joints.row(4))) * 10.f + f.params.Th;
      ASSERT_TRUE((p.array() >= f.params.rayBox->first.array() + 0.0099f).all() &&
                  (p.array() <= f.params.rayBox->second.array() - 0.0099f).all());
    }
  }
  std::filesystem::remove_all(dir);
}

// Hostile annotations (the fuzz target's seed, then damaged): every failure is an hvr::Error naming
// the file and the field, never a library exception, a crash or non-finite frame parameters.
TEST(InterHand, DamagedAnnotationsAreErrorsNamingTheField) {
  HandModel mano = test::makeSyntheticHand(4);
  mano.hands_mean = Eigen::VectorXf::Zero(45);
  std::ifstream f(std::string(HVR_SOURCE_DIR) + "/tests/fuzz/seeds/interhand/one_frame.txt");
  std::stringstream ss;
  ss << f.rdbuf();
  const std::string text = ss.str();
  std::vector<nlohmann::json> d;
  for (size_t s = 0, e; s <= text.size(); s = e + 5) {
    e = text.find("\n---\n", s);
    d.push_back(
        nlohmann::json::parse(text.substr(s, e == std::string::npos ? std::string::npos : e - s)));
    if (e == std::string::npos) break;
  }
  ASSERT_EQ(d.size(), 4u);
  InterHandOptions o;
  o.size = 64;
  ASSERT_EQ(interHandFrames(o, mano, d[0], d[1], d[2], d[3], "seed").size(), 1u)
      << "the seed itself is one valid frame";
  auto expectError = [&](std::vector<nlohmann::json> docs, const std::string& needle,
                         const HandModel& m) {
    try {
      interHandFrames(o, m, docs[0], docs[1], docs[2], docs[3], "ann");
      ADD_FAILURE() << "accepted; expected an error with '" << needle << "'";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  auto damaged = d;
  damaged[1]["0"].erase("camrot");
  expectError(damaged, "camrot", mano);
  damaged = d;
  damaged[0]["annotations"][0]["bbox"] = "wide";
  expectError(damaged, "type must be array", mano);
  damaged = d;
  damaged[1]["0"]["focal"]["400262"][0] = 1e39;  // finite in JSON, infinite as a float
  expectError(damaged, "non-finite", mano);
  damaged = d;
  damaged[3]["0"]["1000"]["right"]["pose"] = std::vector<float>(12, 0.f);
  expectError(damaged, "MANO pose has 12 values, expected 48", mano);
  HandModel noMean = mano;
  noMean.hands_mean.resize(0);
  expectError(d, "hands_mean", noMean);
}

// A left hand (hand_type "left", the "left" MANO parameters, wrist joint 41) in the mirror image of
// a right hand's world - camera, wrist, pose and bbox mirrored (x -> -x; u -> W - 1 - u) - gives
// the right frame's inputs and parameters mirrored: mirrorInput of its input is the right input, Th
// and the ray box are mirrored, and the crop's principal point is the right one's mirrored about
// the crop's centre.
TEST(InterHand, LeftHandsAreTheMirrorImageOfRightHands) {
  HandModel mano = test::makeSyntheticHand(4);
  mano.hands_mean = Eigen::VectorXf::LinSpaced(45, -0.3f, 0.4f);
  const Eigen::DiagonalMatrix<float, 3> S(-1.f, 1.f, 1.f);
  const Mat3f camrot =
      Eigen::AngleAxisf(0.4f, Vec3f(0.2f, 1.f, -0.3f).normalized()).toRotationMatrix();
  const Mat3f camrotL = S * camrot * S;
  const Vec3f campos(120.f, -40.f, -900.f), wrist(10.f, -20.f, 30.f);  // mm (world)
  const int W = 334;
  const float x1 = 100.f, w = 120.f;
  std::vector<float> pose(48), poseL(48);
  for (int k = 0; k < 48; ++k) {
    pose[size_t(k)] = 0.2f * std::sin(float(k * 5 + 1));
    poseL[size_t(k)] = k % 3 == 0 ? pose[size_t(k)] : -pose[size_t(k)];
  }
  const std::vector<float> shape{0.5f, -0.2f, 0, 0, 0, 0, 0, 0, 0, 0};
  nlohmann::json data = {{"images", nlohmann::json::array()},
                         {"annotations", nlohmann::json::array()}};
  nlohmann::json cams, j3d, annot;
  for (int i = 0; i < 2;
       ++i) {  // camera 0: the right hand's world; camera 1: its mirror image, a left hand
    const std::string cam = i == 0 ? "400262" : "400263";
    data["images"].push_back({{"id", 10 + i},
                              {"file_name", "Capture0/ROM03/cam" + cam + "/image1000.jpg"},
                              {"width", W},
                              {"height", 512},
                              {"capture", 0},
                              {"camera", cam},
                              {"frame_idx", 1000 + i}});
    data["annotations"].push_back({{"image_id", 10 + i},
                                   {"bbox", {i == 0 ? x1 : float(W) - x1 - w, 150.0, w, 90.0}},
                                   {"hand_type", i == 0 ? "right" : "left"}});
    std::vector<std::vector<float>> wc(42, std::vector<float>{0, 0, 0});
    const Vec3f wv = i == 0 ? wrist : Vec3f(S * wrist);
    wc[i == 0 ? 20 : 41] = {wv.x(), wv.y(), wv.z()};
    j3d["0"][std::to_string(1000 + i)] = {{"world_coord", wc}};
    const nlohmann::json params = {
        {"pose", i == 0 ? pose : poseL}, {"shape", shape}, {"trans", {0, 0, 0}}};
    annot["0"][std::to_string(1000 + i)] =
        i == 0 ? nlohmann::json{{"right", params}, {"left", nullptr}}
               : nlohmann::json{{"right", nullptr}, {"left", params}};
    const Mat3f R = i == 0 ? camrot : camrotL;
    std::vector<std::vector<float>> cr(3, std::vector<float>(3));
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) cr[size_t(r)][size_t(c)] = R(r, c);
    const Vec3f cp = i == 0 ? campos : Vec3f(S * campos);
    cams["0"]["campos"][cam] = {cp.x(), cp.y(), cp.z()};
    cams["0"]["camrot"][cam] = cr;
    cams["0"]["focal"][cam] = {1200.f, 1190.f};
    cams["0"]["princpt"][cam] = {i == 0 ? 167.f : float(W - 1) - 167.f, 256.f};
  }
  InterHandOptions o;
  o.size = 64;
  const auto both = interHandFrames(o, mano, data, cams, j3d, annot, "mirror");
  ASSERT_EQ(both.size(), 2u);
  const InterHandFrame &r = both[0], &l = both[1];
  EXPECT_EQ(r.side, Side::Right);
  EXPECT_EQ(l.side, Side::Left);
  const FrameInput back = mirrorInput(l.input);
  EXPECT_LT((back.pose45 - r.input.pose45).cwiseAbs().maxCoeff(), 1e-6f)
      << "the left hands_mean is the right one mirrored";
  EXPECT_LT((rodrigues(back.root, 0.f) - rodrigues(r.input.root, 0.f)).cwiseAbs().maxCoeff(),
            2e-5f);
  EXPECT_LT((l.params.Th - Vec3f(S * r.params.Th)).cwiseAbs().maxCoeff(), 1e-4f);
  EXPECT_NEAR(l.params.rayBox->first.x(), -r.params.rayBox->second.x(), 1e-4f);
  EXPECT_NEAR(l.params.rayBox->second.x(), -r.params.rayBox->first.x(), 1e-4f);
  EXPECT_LT(
      (l.params.rayBox->first.tail<2>() - r.params.rayBox->first.tail<2>()).cwiseAbs().maxCoeff(),
      1e-4f);
  EXPECT_NEAR(l.params.cam.K(0, 2), float(o.size) - r.params.cam.K(0, 2), 1e-3f);
  EXPECT_NEAR(l.params.cam.K(1, 2), r.params.cam.K(1, 2), 1e-4f);
  EXPECT_EQ(l.params.cam.K(0, 0), r.params.cam.K(0, 0));
  // Only the hands asked for.
  o.left = false;
  ASSERT_EQ(interHandFrames(o, mano, data, cams, j3d, annot, "mirror").size(), 1u);
  o.left = true;
  o.right = false;
  const auto left = interHandFrames(o, mano, data, cams, j3d, annot, "mirror");
  ASSERT_EQ(left.size(), 1u);
  EXPECT_EQ(left[0].side, Side::Left);
}
