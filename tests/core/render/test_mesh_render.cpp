#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>

#include "core/geometry/camera.h"
#include "core/hand/mano_hd.h"
#include "core/hand/pose.h"
#include "core/render/mesh_render.h"

using namespace hvr;

namespace {
Image renderDemo(int size) {
  const std::string src = HVR_SOURCE_DIR;
  HandModel hd =
      buildManoHD(HandModel::load(src + "/assets/hands/webxr_right.hand.safetensors"), 2);
  HandPose pose = HandPose::load(src + "/assets/poses/demo.pose.json");
  HandOutput o = forwardHand(hd, pose.fullPose(hd), pose.betaVector(hd), pose.transl);
  Camera cam = Camera::lookAtPoints(o.vertices, size);
  return renderMesh(o.vertices, hd.faces, argmaxBones(hd.weights), cam);
}
}  // namespace

// Golden image: tests/golden/mesh_demo_128.exr, written by this test with HVR_UPDATE_GOLDEN=1 - and
// then the test fails (it never compares the image it just wrote with itself): review the new
// golden, commit it, and rerun without the variable. Tolerance: at most 0.5% of pixels may change
// coverage (silhouette rasterisation across ISAs), and over pixels covered in both, RGB RMSE <=
// 0.01 and depth within 1e-4 m for 99% of them.
TEST(MeshRender, DemoMatchesGolden) {
  const int size = 128;
  Image img = renderDemo(size);
  const std::string golden = std::string(HVR_SOURCE_DIR) + "/tests/golden/mesh_demo_128.exr";
  if (std::getenv("HVR_UPDATE_GOLDEN")) {
    std::filesystem::create_directories(std::filesystem::path(golden).parent_path());
    writeExr(golden, img, ExrCompression::Zip);
    FAIL() << "HVR_UPDATE_GOLDEN: wrote " << golden
           << "; review and commit it, then rerun without HVR_UPDATE_GOLDEN";
  }
  ASSERT_TRUE(std::filesystem::exists(golden)) << golden;
  Image ref = readExr(golden);
  ASSERT_EQ(ref.width, size);
  for (const char* c : {"R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "bone"})
    ASSERT_NE(ref.find(c), nullptr) << c;
  const size_t n = size_t(size * size);
  size_t coverDiff = 0, both = 0, zBad = 0, covered = 0, bgNotInf = 0;
  double se = 0;
  for (size_t i = 0; i < n; ++i) {
    bool a = img.find("A")->data[i] > 0.5f, b = ref.find("A")->data[i] > 0.5f;
    covered += a;
    if (img.find("A")->data[i] == 0.f)
      bgNotInf += !std::isinf(img.find("Z")->data[i]);  // background Z = +inf (OpenEXR)
    if (a != b) {
      ++coverDiff;
      continue;
    }
    if (!a) continue;
    ++both;
    for (const char* c : {"R", "G", "B"}) {
      double d = double(img.find(c)->data[i]) - double(ref.find(c)->data[i]);
      se += d * d;
    }
    zBad += std::abs(img.find("Z")->data[i] - ref.find("Z")->data[i]) > 1e-4f;
  }
  EXPECT_GT(covered, n / 8) << "the hand should cover a good part of the frame";
  EXPECT_LE(coverDiff, n / 200);
  EXPECT_LE(std::sqrt(se / double(3 * std::max<size_t>(both, 1))), 0.01);
  EXPECT_LE(zBad, both / 100);
  EXPECT_EQ(bgNotInf, 0u);
  // Every bone id in the image is a valid part, background is kNoBone.
  std::vector<int> seen(kNumJoints, 0);
  for (size_t i = 0; i < n; ++i) {
    uint32_t b = img.find("bone")->idata[i];
    if (img.find("A")->data[i] == 0.f)
      EXPECT_EQ(b, kNoBone);
    else {
      ASSERT_LT(b, uint32_t(kNumJoints));
      seen[b]++;
    }
  }
  int parts = 0;
  for (int s : seen) parts += s > 0;
  EXPECT_GE(parts, 12);
}

TEST(MeshRender, AutoFramingIsSquareCrop13) {
  HandModel m =
      HandModel::load(std::string(HVR_SOURCE_DIR) + "/assets/hands/webxr_right.hand.safetensors");
  Camera c = Camera::lookAtPoints(m.v_template, 256);
  float x0 = 1e9f, x1 = -1e9f, y0 = 1e9f, y1 = -1e9f;
  for (Eigen::Index v = 0; v < m.v_template.rows(); ++v) {
    auto p = c.project(m.v_template.row(v).transpose());
    x0 = std::min(x0, p.x());
    x1 = std::max(x1, p.x());
    y0 = std::min(y0, p.y());
    y1 = std::max(y1, p.y());
  }
  EXPECT_NEAR(std::max(x1 - x0, y1 - y0), 256.f / 1.3f, 0.05f);
  EXPECT_NEAR(0.5f * (x0 + x1), 128.f, 0.05f);
  EXPECT_NEAR(0.5f * (y0 + y1), 128.f, 0.05f);
}
