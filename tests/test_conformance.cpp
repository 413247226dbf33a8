// Conformance against the original HandAvatar code on one frame (../shared/conformance/official-case-1).
// Skipped, with a message, when the folder is absent (HVR_CONFORMANCE_DIR overrides the location).
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "core/avatar.h"
#include "core/frame_state.h"
#include "core/npy.h"

using namespace hvr;

namespace {

std::string caseDir() {
  if (const char* e = std::getenv("HVR_CONFORMANCE_DIR")) return e;
  return std::string(HVR_SOURCE_DIR) + "/../shared/conformance/official-case-1";
}

struct Case {
  Avatar avatar;
  nlohmann::json input;
  TensorFile refs, samples, points;
  std::array<kern::RowMat, 16> partSamples;
  FrameInput frameInput;
};

Case* loadCase() {
  static std::unique_ptr<Case> c;
  static bool tried = false;
  if (tried) return c.get();
  tried = true;
  const std::string d = caseDir();
  if (!std::filesystem::exists(d + "/latest.tar")) return nullptr;
  c = std::make_unique<Case>();
  c->avatar = Avatar::load(d + "/latest.tar");
  std::ifstream f(d + "/input.json");
  c->input = nlohmann::json::parse(f);
  c->refs = readNpz(d + "/frame_refs.npz");
  c->samples = readNpz(d + "/part_samples.npz");
  c->points = readNpz(d + "/pairof_points.npz");
  auto lp = c->samples.get("local_points", {16, 256, 3}).toFloat();
  auto ln = c->samples.get("local_normals", {16, 256, 3}).toFloat();
  for (int k = 0; k < 16; ++k) {
    c->partSamples[size_t(k)].resize(256, 6);
    for (int i = 0; i < 256; ++i)
      for (int j = 0; j < 3; ++j) {
        c->partSamples[size_t(k)](i, j) = lp[size_t((k * 256 + i) * 3 + j)];
        c->partSamples[size_t(k)](i, 3 + j) = ln[size_t((k * 256 + i) * 3 + j)];
      }
  }
  auto pv = c->input["dst_posevec_float32"].get<std::vector<float>>();
  auto root = c->input["root_rotation_axis_angle_cam"].get<std::vector<float>>();
  for (int i = 0; i < 45; ++i) c->frameInput.pose45[i] = pv[size_t(i)];
  c->frameInput.poseHasOffset = true;
  c->frameInput.root = Vec3f(root[0], root[1], root[2]);
  c->frameInput.partSamples = &c->partSamples;
  return c.get();
}

#define REQUIRE_CASE()                                                                                   \
  Case* C = loadCase();                                                                                  \
  if (!C) GTEST_SKIP() << "conformance data not found at " << caseDir() << " (set HVR_CONFORMANCE_DIR)"; \
  (void)C

// max |a - b| / (max |b| + tiny) over a tensor
template <typename A>
double relErr(const A& a, const std::vector<float>& b) {
  double m = 0, s = 0;
  for (size_t i = 0; i < b.size(); ++i) {
    m = std::max(m, std::abs(double(a[i]) - double(b[i])));
    s = std::max(s, std::abs(double(b[i])));
  }
  return m / std::max(s, 1e-30);
}

}  // namespace

TEST(Conformance, FrameStagesMatchReference) {
  REQUIRE_CASE();
  FrameState fs = buildFrame(C->avatar, C->frameInput);
  auto fp = C->refs.get("full_pose", {48}).toFloat();
  EXPECT_LT(relErr(fs.fullPose.data(), fp), 1e-6);
  auto sv = C->refs.get("shaped_verts", {12337, 3}).toFloat();
  EXPECT_LT(relErr(fs.shaped.data(), sv), 1e-5) << "M_shape offsets + re-centring";
  auto pv = C->refs.get("posed_vertices", {12338, 3}).toFloat();
  EXPECT_LT(relErr(fs.posed.data(), pv), 1e-5) << "posed MANO-HD + seal";
  auto jt = C->refs.get("joints", {21, 3}).toFloat();
  EXPECT_LT(relErr(fs.joints.data(), jt), 1e-5);
  auto bt = C->refs.get("bone_trans", {16, 4, 4}).toFloat();
  std::vector<float> mine;
  for (int k = 0; k < 16; ++k)
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) mine.push_back(fs.boneTrans[size_t(k)](r, c));
  EXPECT_LT(relErr(mine, bt), 1e-5);
  auto bc = C->refs.get("bbox_center", {16, 3}).toFloat(), bs = C->refs.get("bbox_size", {16, 3}).toFloat();
  std::vector<float> c2, s2;
  for (int k = 0; k < 16; ++k)
    for (int j = 0; j < 3; ++j) {
      c2.push_back(fs.boxCenter[size_t(k)][j]);
      s2.push_back(fs.boxSize[size_t(k)][j]);
    }
  EXPECT_LT(relErr(c2, bc), 1e-4);
  EXPECT_LT(relErr(s2, bs), 1e-4);
  auto gp = C->refs.get("global_points", {4096, 3}).toFloat();
  EXPECT_LT(relErr(fs.anchors.data(), gp), 1e-5);
  auto lat = readNpy(caseDir() + "/part_latents.npy").toFloat();
  EXPECT_LT(relErr(fs.pairof.z.data(), lat), 1e-4) << "Q_part codes from the injected samples";
  std::printf("rel errors: shaped %.2e posed %.2e joints %.2e bone %.2e boxsize %.2e anchors %.2e latents %.2e\n", relErr(fs.shaped.data(), sv), relErr(fs.posed.data(), pv), relErr(fs.joints.data(), jt), relErr(mine, bt), relErr(s2, bs), relErr(fs.anchors.data(), gp), relErr(fs.pairof.z.data(), lat));
}
