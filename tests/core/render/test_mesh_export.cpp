// Mesh export (core/render/mesh_export): the grid-and-extraction path on analytic fields, the
// default avatar's occupancy surface against its posed proxy, and the encoders read back.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "core/formats/tinygltf.h"

#include "core/avatar/avatar.h"
#include "core/hand/pose.h"
#include "core/render/frame_state.h"
#include "core/render/mesh_export.h"

using namespace hvr;

namespace {

// A smooth occupancy-like field: 0.5 exactly on the surface of the signed distance sd (negative
// inside).
float occupancyOf(float sd) { return 1.f / (1.f + std::exp(sd / 0.05f)); }

float segmentDistance(const Eigen::Vector3f& p, const Eigen::Vector3f& a,
                      const Eigen::Vector3f& b) {
  const Eigen::Vector3f ab = b - a;
  const float t = std::clamp((p - a).dot(ab) / ab.squaredNorm(), 0.f, 1.f);
  return (p - (a + t * ab)).norm();
}

}  // namespace

// A sphere and a capsule: every vertex within a tenth of a voxel of the true surface (linear
// interpolation along grid edges of a smooth field), closed, outward-facing, the right volume.
TEST(MeshExport, AnalyticFieldsGiveTheirSurfaces) {
  const Eigen::Vector3f c(0.1f, -0.2f, 0.05f);
  const float r = 0.5f;
  const FieldFn sphere = [&](const float* x, int64_t n, float* v) {
    for (int64_t i = 0; i < n; ++i)
      v[i] = occupancyOf((Eigen::Vector3f(x[3 * i], x[3 * i + 1], x[3 * i + 2]) - c).norm() - r);
  };
  ExtractedMesh m = extractLevelSet(sphere, c.array() - 0.6f, c.array() + 0.6f, 48, 0.5f);
  ASSERT_GT(m.V.rows(), 1000);
  EXPECT_TRUE(isClosedManifold(m));
  float worst = 0;
  for (Eigen::Index i = 0; i < m.V.rows(); ++i)
    worst = std::max(worst, std::abs((Eigen::Vector3f(m.V.row(i)) - c).norm() - r));
  const double vol = enclosedVolume(m), truth = 4.0 / 3.0 * M_PI * r * r * r;
  std::printf(
      "sphere: voxel %.4f, %lld vertices, worst |d| %.5f (%.3f voxel), volume %.5f vs %.5f\n",
      m.voxel, (long long)m.V.rows(), worst, worst / m.voxel, vol, truth);
  EXPECT_LT(worst, 0.1f * m.voxel);
  EXPECT_NEAR(vol, truth, 0.01 * truth);

  const Eigen::Vector3f a(-0.3f, 0.f, 0.f), b(0.4f, 0.2f, -0.1f);
  const float rc = 0.2f;
  const FieldFn capsule = [&](const float* x, int64_t n, float* v) {
    for (int64_t i = 0; i < n; ++i)
      v[i] = occupancyOf(
          segmentDistance(Eigen::Vector3f(x[3 * i], x[3 * i + 1], x[3 * i + 2]), a, b) - rc);
  };
  m = extractLevelSet(capsule, Eigen::Vector3f(-0.55f, -0.25f, -0.35f),
                      Eigen::Vector3f(0.65f, 0.45f, 0.25f), 64, 0.5f);
  EXPECT_TRUE(isClosedManifold(m));
  worst = 0;
  for (Eigen::Index i = 0; i < m.V.rows(); ++i)
    worst = std::max(worst, std::abs(segmentDistance(m.V.row(i), a, b) - rc));
  const double capVol = enclosedVolume(m),
               capTruth = M_PI * rc * rc * (b - a).norm() + 4.0 / 3.0 * M_PI * rc * rc * rc;
  std::printf("capsule: voxel %.4f, worst |d| %.5f (%.3f voxel), volume %.5f vs %.5f\n", m.voxel,
              worst, worst / m.voxel, capVol, capTruth);
  EXPECT_LT(worst, 0.1f * m.voxel);
  EXPECT_NEAR(capVol, capTruth, 0.01 * capTruth);

  EXPECT_THROW(extractLevelSet(sphere, c, c, 48, 0.5f), std::exception) << "empty bounds";
  EXPECT_THROW(extractLevelSet(sphere, c.array() - 1.f, c.array() + 1.f, 2, 0.5f), std::exception)
      << "resolution";
}

// The default avatar's surface for the demo pose: closed, and within a few millimetres of the posed
// MANO-HD proxy the avatar was fitted around (measured at resolution 64: mean 0.9 mm, 95 % 3.6 mm).
TEST(MeshExport, DefaultAvatarMeshIsClosedAndHugsItsProxy) {
  const Avatar a = Avatar::load(std::string(HVR_SOURCE_DIR) +
                                "/assets/avatars/default_right.avatar.safetensors");
  const HandPose pose =
      HandPose::load(std::string(HVR_SOURCE_DIR) + "/assets/poses/demo.pose.json");
  FrameInput in;
  for (int i = 0; i < 45; ++i) in.pose45[i] = pose.hand[size_t(i)];
  in.root = pose.global_orient;
  const FrameState fs = buildFrame(a, in);
  MeshExportOptions opt;
  opt.resolution = 64;
  const ExtractedMesh m = avatarMesh(a, fs, opt);
  ASSERT_GT(m.V.rows(), 1000);
  EXPECT_TRUE(isClosedManifold(m));
  ASSERT_EQ(m.albedo.rows(), m.V.rows());
  EXPECT_GT(m.albedo.minCoeff(), -0.05f);
  EXPECT_LT(m.albedo.maxCoeff(), 1.05f);
  const MatX3f proxy = fs.posed / a.cfg.scale;
  std::vector<float> d = distancesToMesh(m, proxy, fs.sealedFaces);
  double mean = 0;
  for (float v : d) mean += v / double(d.size());
  std::sort(d.begin(), d.end());
  const float p95 = d[size_t(0.95 * double(d.size()))];
  std::printf(
      "default avatar at 64: voxel %.2f mm, %lld vertices, distance to proxy mean %.2f mm, 95th "
      "percentile %.2f mm, max %.2f mm\n",
      1e3 * m.voxel, (long long)m.V.rows(), 1e3 * mean, 1e3 * p95, 1e3 * d.back());
  EXPECT_LT(mean, 0.002);
  EXPECT_LT(p95, 0.006f);
  // The same mesh, encoded and read back.
  const std::string glb = encodeGlb(m);
  tinygltf::Model model;
  tinygltf::TinyGLTF loader;
  std::string err, warn;
  ASSERT_TRUE(loader.LoadBinaryFromMemory(&model, &err, &warn,
                                          reinterpret_cast<const unsigned char*>(glb.data()),
                                          unsigned(glb.size())))
      << err;
  ASSERT_EQ(model.meshes.size(), 1u);
  const tinygltf::Primitive& prim = model.meshes[0].primitives[0];
  EXPECT_EQ(model.accessors[size_t(prim.attributes.at("POSITION"))].count, size_t(m.V.rows()));
  EXPECT_EQ(model.accessors[size_t(prim.indices)].count, size_t(3 * m.F.rows()));
  EXPECT_TRUE(prim.attributes.count("COLOR_0"));
  const std::string ply = encodePly(m);
  const std::string header = "element vertex " + std::to_string(m.V.rows()) + "\n";
  EXPECT_NE(ply.find(header), std::string::npos);
  const size_t body = ply.find("end_header\n") + 11;
  EXPECT_EQ(ply.size() - body, size_t(m.V.rows()) * 15 + size_t(m.F.rows()) * 13);
  float v0[3];
  std::memcpy(v0, ply.data() + body, 12);
  EXPECT_EQ(v0[0], m.V(0, 0));
  const std::string obj = encodeObj(m);
  EXPECT_EQ(size_t(std::count(obj.begin(), obj.end(), '\n')), size_t(1 + m.V.rows() + m.F.rows()));
}
