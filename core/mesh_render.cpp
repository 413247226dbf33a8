#include "core/mesh_render.h"

#include <embree3/rtcore.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <cmath>
#include <memory>

#include "core/embree_mesh.h"
#include "core/error.h"

namespace hvr {

std::vector<uint8_t> argmaxBones(const MatXf& weights) {
  std::vector<uint8_t> b(static_cast<size_t>(weights.rows()));
  for (Eigen::Index v = 0; v < weights.rows(); ++v) {
    Eigen::Index k;
    weights.row(v).maxCoeff(&k);
    b[size_t(v)] = uint8_t(k);
  }
  return b;
}

void setCameraAttributes(const Camera& cam, Image* img) {
  img->hasCamera = true;
  Mat4f w2c = Mat4f::Identity();
  w2c.topLeftCorner<3, 3>() = cam.R;
  w2c.topRightCorner<3, 1>() = cam.t;
  img->worldToCamera = w2c;
  // NDC in [-1, 1] from pixel coordinates (x right, y down); projective, w = camera depth.
  Mat4f K = Mat4f::Zero();
  K(0, 0) = 2.f * cam.fx / float(cam.width);
  K(0, 2) = 2.f * cam.cx / float(cam.width) - 1.f;
  K(1, 1) = 2.f * cam.fy / float(cam.height);
  K(1, 2) = 2.f * cam.cy / float(cam.height) - 1.f;
  K(2, 2) = 1.f;
  K(3, 2) = 1.f;
  img->worldToNDC = K * w2c;
}

namespace {

inline uint64_t mix64(uint64_t x) {
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}
inline float u01(uint64_t h) { return float(h >> 40) * (1.f / 16777216.f); }
}  // namespace

Image renderMesh(const MatX3f& V, const MatX3i& F, const std::vector<uint8_t>& vertexBone, const Camera& cam,
                 const MeshRenderOptions& opt) {
  cam.validate();
  if (vertexBone.size() < size_t(V.rows())) fail("mesh render: vertex bone table shorter than the vertex count");
  const EmbreeMesh mesh(V, F);

  // Smooth vertex normals (area weighted).
  MatX3f N = MatX3f::Zero(V.rows(), 3);
  for (Eigen::Index f = 0; f < F.rows(); ++f) {
    Vec3f a = V.row(F(f, 0)), b = V.row(F(f, 1)), c = V.row(F(f, 2));
    Vec3f n = (b - a).cross(c - a);
    for (int k = 0; k < 3; ++k) N.row(F(f, k)) += n.transpose();
  }
  for (Eigen::Index v = 0; v < V.rows(); ++v) {
    float l = N.row(v).norm();
    if (l > 0) N.row(v) /= l;
  }

  const int W = cam.width, H = cam.height;
  Image img;
  img.width = W;
  img.height = H;
  for (const char* c : {"R", "G", "B", "A"}) img.add(c, PixelType::Half);
  img.add("Z", PixelType::Float);
  for (const char* c : {"N.X", "N.Y", "N.Z"}) img.add(c, PixelType::Half);
  img.add("bone", PixelType::UInt);
  float* R = img.channels[0].data.data();
  float* G = img.channels[1].data.data();
  float* B = img.channels[2].data.data();
  float* A = img.channels[3].data.data();
  float* Z = img.channels[4].data.data();
  float* NX = img.channels[5].data.data();
  float* NY = img.channels[6].data.data();
  float* NZ = img.channels[7].data.data();
  uint32_t* BONE = img.channels[8].idata.data();

  tbb::parallel_for(tbb::blocked_range<int>(0, H), [&](const tbb::blocked_range<int>& rows) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    for (int y = rows.begin(); y < rows.end(); ++y) {
      for (int x0 = 0; x0 < W; x0 += 8) {
        alignas(32) RTCRayHit8 rh;
        alignas(32) int valid[8];
        Vec3f dirs[8];
        for (int i = 0; i < 8; ++i) {
          int x = x0 + i;
          valid[i] = x < W ? -1 : 0;
          Vec3f o, d;
          cam.ray(float(x), float(y), &o, &d);
          dirs[i] = d;
          rh.ray.org_x[i] = o.x(); rh.ray.org_y[i] = o.y(); rh.ray.org_z[i] = o.z();
          rh.ray.dir_x[i] = d.x(); rh.ray.dir_y[i] = d.y(); rh.ray.dir_z[i] = d.z();
          rh.ray.tnear[i] = 0.f;
          rh.ray.tfar[i] = std::numeric_limits<float>::infinity();
          rh.ray.mask[i] = 0xffffffffu; rh.ray.time[i] = 0.f; rh.ray.id[i] = unsigned(i); rh.ray.flags[i] = 0;
          rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
          rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
        }
        rtcIntersect8(valid, mesh.scene(), &ctx, &rh);
        for (int i = 0; i < 8 && x0 + i < W; ++i) {
          const size_t p = size_t(y) * size_t(W) + size_t(x0 + i);
          if (rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) {
            R[p] = opt.background.x(); G[p] = opt.background.y(); B[p] = opt.background.z();
            A[p] = 0.f; Z[p] = 0.f; BONE[p] = kNoBone;
            continue;
          }
          const unsigned f = rh.hit.primID[i];
          const float u = rh.hit.u[i], v = rh.hit.v[i], w0 = 1.f - u - v;
          const int i0 = F(f, 0), i1 = F(f, 1), i2 = F(f, 2);
          Vec3f n = (w0 * N.row(i0) + u * N.row(i1) + v * N.row(i2)).transpose().normalized();
          const Vec3f dn = dirs[i].normalized();
          if (n.dot(dn) > 0) n = -n;
          const float t = rh.ray.tfar[i];
          const Vec3f hit = Vec3f(rh.ray.org_x[i], rh.ray.org_y[i], rh.ray.org_z[i]) + t * dirs[i];
          // Ambient occlusion: cosine-weighted hemisphere, seeded by (seed, pixel).
          Vec3f tx = std::abs(n.x()) < 0.9f ? Vec3f::UnitX().cross(n).normalized() : Vec3f::UnitY().cross(n).normalized();
          Vec3f ty = n.cross(tx);
          int unoccluded = 0;
          for (int s = 0; s < opt.aoSamples; ++s) {
            uint64_t h = mix64(opt.seed ^ mix64(p * 131u + unsigned(s)));
            float r1 = u01(h), r2 = u01(mix64(h));
            float rr = std::sqrt(r1), phi = 6.2831853f * r2;
            Vec3f d = (rr * std::cos(phi)) * tx + (rr * std::sin(phi)) * ty + std::sqrt(std::max(0.f, 1.f - r1)) * n;
            RTCRay ray;
            Vec3f o = hit + 1e-5f * n;
            ray.org_x = o.x(); ray.org_y = o.y(); ray.org_z = o.z();
            ray.dir_x = d.x(); ray.dir_y = d.y(); ray.dir_z = d.z();
            ray.tnear = 0.f; ray.tfar = opt.aoDistance; ray.mask = 0xffffffffu; ray.time = 0.f; ray.id = 0; ray.flags = 0;
            rtcOccluded1(mesh.scene(), &ctx, &ray);
            if (ray.tfar >= 0.f) ++unoccluded;
          }
          const float ao = opt.aoSamples > 0 ? float(unoccluded) / float(opt.aoSamples) : 1.f;
          const float lambert = std::max(0.f, -n.dot(dn));
          const float shade = (0.15f + 0.85f * lambert) * (0.35f + 0.65f * ao);
          R[p] = opt.albedo.x() * shade; G[p] = opt.albedo.y() * shade; B[p] = opt.albedo.z() * shade;
          A[p] = 1.f;
          Z[p] = (cam.R * (hit) + cam.t).z();
          const Vec3f nc = cam.R * n;
          NX[p] = nc.x(); NY[p] = nc.y(); NZ[p] = nc.z();
          const float wmax = std::max({w0, u, v});
          const int nearest = wmax == w0 ? i0 : (wmax == u ? i1 : i2);
          BONE[p] = vertexBone[size_t(nearest)];
        }
      }
    }
  });
  setCameraAttributes(cam, &img);
  return img;
}

}  // namespace hvr
