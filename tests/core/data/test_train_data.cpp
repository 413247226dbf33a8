// Training-data building blocks: mesh inside test, vertex ambient occlusion, the reference crop,
// the procedural albedo.
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "core/data/synth.h"
#include "core/hand/mano_hd.h"
#include "core/render/mesh_render.h"

using namespace hvr;

namespace {
// Axis-aligned box [-h, h]^3 + c, outward-facing triangles.
void box(const Vec3f& c, float h, MatX3f* V, MatX3i* F) {
  const int v0 = int(V->rows());
  V->conservativeResize(v0 + 8, 3);
  for (int i = 0; i < 8; ++i)
    V->row(v0 + i) =
        (c + h * Vec3f(i & 1 ? 1.f : -1.f, i & 2 ? 1.f : -1.f, i & 4 ? 1.f : -1.f)).transpose();
  const int q[6][4] = {{0, 2, 3, 1}, {4, 5, 7, 6}, {0, 1, 5, 4},
                       {2, 6, 7, 3}, {0, 4, 6, 2}, {1, 3, 7, 5}};
  const int f0 = int(F->rows());
  F->conservativeResize(f0 + 12, 3);
  for (int s = 0; s < 6; ++s) {
    F->row(f0 + 2 * s) << v0 + q[s][0], v0 + q[s][1], v0 + q[s][2];
    F->row(f0 + 2 * s + 1) << v0 + q[s][0], v0 + q[s][2], v0 + q[s][3];
  }
}

// The cast-shadow scene: a floor (a 1 m quad at z = 0, every vertex normal +z), a camera looking
// straight down from 1 m (128x128, f 500 px) and a key light from +x+z at 45 degrees; cubes added
// with box() cast their projection along the light onto the floor.
struct FloorScene {
  MatX3f V = MatX3f(4, 3);
  MatX3i F = MatX3i(2, 3);
  Vec3f key = Vec3f(1, 0, 1).normalized();
  Camera cam;
  MatX3f albedo;
  std::vector<float> ao;
  FloorScene() {
    V << -0.5f, -0.5f, 0.f, 0.5f, -0.5f, 0.f, 0.5f, 0.5f, 0.f, -0.5f, 0.5f, 0.f;
    F << 0, 1, 2, 0, 2, 3;
    cam.fx = cam.fy = 500.f;
    cam.cx = cam.cy = 64.f;
    cam.width = cam.height = 128;
    cam.R = Vec3f(1, -1, -1).asDiagonal();
    cam.t = Vec3f(0, 0, 1);
  }
  // Synthetic-mode options (albedo 0.5, no ambient occlusion) with the key light; call after the
  // last box().
  MeshRenderOptions options() {
    albedo = MatX3f::Constant(V.rows(), 3, 0.5f);
    ao.assign(size_t(V.rows()), 1.f);
    MeshRenderOptions ro;
    ro.vertexAlbedo = &albedo;
    ro.vertexAO = &ao;
    ro.ambient = 0.2f;
    ro.keyLight = &key;
    ro.keyWeight = 0.6f;
    return ro;
  }
  // The value of a layer at the pixel of floor point (x, y, 0).
  float at(const Channel* c, float x, float y) const {
    const Eigen::Vector2f uv = cam.project(Vec3f(x, y, 0));
    return c->data[size_t(std::lround(uv.y())) * 128 + size_t(std::lround(uv.x()))];
  }
};
}  // namespace

TEST(TrainData, InsideMeshMatchesAnalyticBoxes) {
  MatX3f V(0, 3);
  MatX3i F(0, 3);
  box(Vec3f(0, 0, 0), 1.f, &V, &F);
  box(Vec3f(3, 0.5f, 0), 0.5f, &V, &F);  // a second, disjoint component
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-2.f, 4.f);
  std::vector<float> pts;
  std::vector<uint8_t> expect;
  while (expect.size() < 20000) {
    const Vec3f p(u(rng), u(rng) * 0.5f, u(rng) * 0.5f);
    const Vec3f a = p.cwiseAbs(), b = (p - Vec3f(3, 0.5f, 0)).cwiseAbs();
    const float da = a.maxCoeff() - 1.f, db = b.maxCoeff() - 0.5f;
    if (std::abs(da) < 1e-3f || std::abs(db) < 1e-3f) continue;  // too close to call
    pts.insert(pts.end(), {p.x(), p.y(), p.z()});
    expect.push_back(da < 0 || db < 0);
  }
  const auto got = insideMesh(V, F, pts.data(), expect.size());
  int wrong = 0, inside = 0;
  for (size_t i = 0; i < expect.size(); ++i) {
    wrong += got[i] != expect[i];
    inside += expect[i];
  }
  EXPECT_EQ(wrong, 0) << "of " << expect.size();
  EXPECT_GT(inside, 1000);
}

TEST(TrainData, AmbientOcclusionIsOneOnAConvexMeshAndLowerInACrevice) {
  MatX3f V(0, 3);
  MatX3i F(0, 3);
  box(Vec3f(0, 0, 0), 0.01f, &V, &F);
  auto ao = vertexAmbientOcclusion(V, F, 64, 0.03f, 1);
  for (float a : ao) EXPECT_EQ(a, 1.f);
  // A second box 2 mm beside the first: the facing corners see it.
  box(Vec3f(0.022f, 0, 0), 0.01f, &V, &F);
  ao = vertexAmbientOcclusion(V, F, 256, 0.03f, 1);
  EXPECT_EQ(ao, vertexAmbientOcclusion(V, F, 256, 0.03f, 1)) << "deterministic";
  // Corner normals are the box diagonals, so only part of each corner's hemisphere sees the
  // neighbour.
  float facing = 0;
  for (int i = 0; i < 8; ++i) {
    if (i & 1)
      facing += ao[size_t(i)] / 4;  // +x corners of the first box
    else
      EXPECT_EQ(ao[size_t(i)], 1.f) << i;
    EXPECT_LE(ao[size_t(i)], 1.f);
  }
  EXPECT_LT(facing, 0.99f);
}

TEST(TrainData, KeyLightCastsTheOccludersShadowOnTheFloor) {
  // A 2 cm cube floating 5 cm above the floor: its shadow is x in [-7, -3] cm, |y| < 1 cm.
  FloorScene sc;
  box(Vec3f(0, 0, 0.05f), 0.01f, &sc.V, &sc.F);
  MeshRenderOptions ro = sc.options();
  const MatX3f& V = sc.V;
  const MatX3i& F = sc.F;
  const Camera& cam = sc.cam;
  const Image img = renderMesh(V, F, std::vector<uint8_t>(size_t(V.rows()), 0), cam, ro);
  const Channel *shade = img.find("shading.Y"), *lit = img.find("shading_lit.Y"),
                *shadow = img.find("shadow.Y");
  ASSERT_TRUE(shade && lit && shadow);
  auto at = [&](const Channel* c, float x, float y) { return sc.at(c, x, y); };
  // Floor, camera straight above: camera Lambert 1 (at the image centre; ~0.99 at 5 cm), key
  // Lambert 1/sqrt(2).
  for (float x : {-0.06f, -0.05f, -0.04f}) {
    EXPECT_EQ(at(shadow, x, 0.f), 1.f) << x;
    // cos of the view ray against the floor normal
    const float camL = 1.f / std::sqrt(1.f + x * x);
    EXPECT_NEAR(at(shade, x, 0.f), 0.2f + 0.8f * 0.4f * camL, 2e-3f) << x;
    EXPECT_NEAR(at(lit, x, 0.f), 0.2f + 0.8f * (0.4f * camL + 0.6f / std::sqrt(2.f)), 2e-3f) << x;
  }
  for (float x :
       {0.04f, 0.06f, -0.05f}) {  // beside the shadow (and at y = 2 cm, beside it sideways)
    const float y = x == -0.05f ? 0.02f : 0.f;
    EXPECT_EQ(at(shadow, x, y), 0.f) << x;
    EXPECT_EQ(at(shade, x, y), at(lit, x, y)) << x;
  }
  // Without the key light the layers are absent and the shading is the camera light's.
  ro.keyLight = nullptr;
  const Image plain = renderMesh(V, F, std::vector<uint8_t>(size_t(V.rows()), 0), cam, ro);
  EXPECT_EQ(plain.find("shadow.Y"), nullptr);
  EXPECT_NEAR(plain.find("shading.Y")->data[64 * 128 + 30],
              0.2f + 0.8f * 1.f / std::sqrt(1.f + std::pow((30 - 64) / 500.f, 2.f)), 2e-3f);
}

TEST(TrainData, ShadingWithoutAGroupsCastShadowsLiftsOnlyTheShadowsThatGroupCasts) {
  // The floor scene with two cubes: bone 1 at x = 0 (shadow x in [-7, -3] cm) and bone 2 at
  // y = 10 cm (shadow x in [-7, -3] cm, y in [9, 11] cm). Without bone 1's cast shadows its shadow
  // is lit and bone 2's stays; a group of a bone nothing has (3) changes nothing.
  FloorScene sc;
  std::vector<uint8_t> bone(4, 0);
  box(Vec3f(0, 0, 0.05f), 0.01f, &sc.V, &sc.F);
  bone.resize(size_t(sc.V.rows()), 1);
  box(Vec3f(0, 0.1f, 0.05f), 0.01f, &sc.V, &sc.F);
  bone.resize(size_t(sc.V.rows()), 2);
  MeshRenderOptions ro = sc.options();
  ro.unshadowGroups = {{"first", {1}}, {"none", {3}}};
  const Image img = renderMesh(sc.V, sc.F, bone, sc.cam, ro);
  const Channel *shade = img.find("shading.Y"), *lit = img.find("shading_lit.Y"),
                *without = img.find("shading_without_first.Y"),
                *none = img.find("shading_without_none.Y");
  ASSERT_TRUE(shade && lit && without && none);
  EXPECT_EQ(without, &img.channels[15]) << "the groups' layers follow shading_lit";
  auto at = [&](const Channel* c, float x, float y) { return sc.at(c, x, y); };
  for (float x : {-0.06f, -0.05f, -0.04f}) {
    EXPECT_LT(at(shade, x, 0.f), at(lit, x, 0.f) - 0.2f) << x;  // bone 1's shadow
    EXPECT_EQ(at(without, x, 0.f), at(lit, x, 0.f)) << x;
    EXPECT_EQ(at(none, x, 0.f), at(shade, x, 0.f)) << x;
    EXPECT_LT(at(shade, x, 0.1f), at(lit, x, 0.1f) - 0.2f) << x;  // bone 2's shadow stays
    EXPECT_EQ(at(without, x, 0.1f), at(shade, x, 0.1f)) << x;
  }
  for (float x : {0.04f, 0.06f}) EXPECT_EQ(at(without, x, 0.f), at(shade, x, 0.f)) << x;
  EXPECT_EQ(none->data, shade->data);
}

TEST(TrainData, CropResamplesALinearRampExactly) {
  Image8 im;
  im.width = 200;
  im.height = 120;
  im.channels = 1;
  im.px.resize(size_t(im.width * im.height));
  for (int y = 0; y < im.height; ++y)
    for (int x = 0; x < im.width; ++x)
      im.px[size_t(y * im.width + x)] = uint8_t(x + y);  // <= 255 inside
  InterHandFrame f;
  f.cropScale = 1.6f;
  f.cropCenter = Eigen::Vector2f(90.f, 60.f);
  const int S = 64;
  const auto out = cropImage(im, f, S, 3);
  for (int y = 0; y < S; ++y)
    for (int x = 0; x < S; ++x) {
      const float sx = (float(x) - 32.f) / 1.6f + 90.f, sy = (float(y) - 32.f) / 1.6f + 60.f;
      for (int c = 0; c < 3; ++c)
        EXPECT_NEAR(out[size_t((y * S + x) * 3 + c)] * 255.f, sx + sy, 2e-3f) << x << "," << y;
    }
  // Outside the image: zero (the reference border), fading over the last pixel.
  f.cropCenter = Eigen::Vector2f(-100.f, -100.f);
  for (float v : cropImage(im, f, 8, 1)) EXPECT_EQ(v, 0.f);
}

TEST(TrainData, ProceduralAlbedoSeparatesPalmAndBackAndIsDeterministic) {
  const HandModel hd = buildManoHD(
      HandModel::load(std::string(HVR_SOURCE_DIR) + "/assets/hands/webxr_right.hand.safetensors"),
      1);
  const MatX3f A = proceduralAlbedo(hd), B = proceduralAlbedo(hd);
  EXPECT_EQ((A - B).cwiseAbs().maxCoeff(), 0.f);
  const MatX3f N = vertexNormals(hd.v_template, hd.faces), J = hd.J_regressor * hd.v_template;
  const Vec3f palm = (Vec3f(J.row(1) - J.row(0))).cross(Vec3f(J.row(7) - J.row(0))).normalized();
  double front = 0, back = 0;
  int nf = 0, nb = 0, nails = 0;
  for (Eigen::Index v = 0; v < A.rows(); ++v) {
    const float s = N.row(v).dot(palm), lum = A.row(v).mean();
    EXPECT_GE(A.row(v).minCoeff(), 0.f);
    EXPECT_LE(A.row(v).maxCoeff(), 1.f);
    if (s > 0.6f) front += lum, ++nf;
    if (s < -0.6f) back += lum, ++nb;
    nails += lum > 0.82f && s < -0.3f;
  }
  ASSERT_GT(nf, 100);
  ASSERT_GT(nb, 100);
  EXPECT_GT(front / nf - back / nb, 0.08) << "palm side lighter than the back";
  EXPECT_GT(nails, 10) << "light nail vertices on the back of the finger tips";
}
