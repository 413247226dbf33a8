#include "core/geometry/mesh_query.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <cmath>

#include "core/base/error.h"
#include "core/base/random.h"
#include "core/geometry/embree_mesh.h"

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

MatX3f vertexNormals(const MatX3f& V, const MatX3i& F) {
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
  return N;
}

Vec3f cosineDirection(const Vec3f& n, float r1, float r2) {
  Vec3f tx = std::abs(n.x()) < 0.9f ? Vec3f::UnitX().cross(n).normalized()
                                    : Vec3f::UnitY().cross(n).normalized();
  Vec3f ty = n.cross(tx);
  float rr = std::sqrt(r1), phi = 6.2831853f * r2;
  return (rr * std::cos(phi)) * tx + (rr * std::sin(phi)) * ty +
         std::sqrt(std::max(0.f, 1.f - r1)) * n;
}
bool occluded(RTCScene scene, RTCIntersectContext* ctx, const Vec3f& o, const Vec3f& d,
              float tfar) {
  RTCRay ray;
  ray.org_x = o.x();
  ray.org_y = o.y();
  ray.org_z = o.z();
  ray.dir_x = d.x();
  ray.dir_y = d.y();
  ray.dir_z = d.z();
  ray.tnear = 0.f;
  ray.tfar = tfar;
  ray.mask = 0xffffffffu;
  ray.time = 0.f;
  ray.id = 0;
  ray.flags = 0;
  rtcOccluded1(scene, ctx, &ray);
  return ray.tfar < 0.f;
}

std::vector<uint8_t> insideMesh(const MatX3f& V, const MatX3i& F, const float* pts, size_t n) {
  const EmbreeMesh mesh(V, F);
  const Vec3f dirs[3] = {Vec3f(0.5773f, 0.5774f, 0.5774f).normalized(),
                         Vec3f(-0.3012f, 0.8112f, -0.5011f).normalized(),
                         Vec3f(0.7071f, -0.3001f, -0.6402f).normalized()};
  std::vector<uint8_t> out(n, 0);
  tbb::parallel_for(tbb::blocked_range<size_t>(0, n, 512),
                    [&](const tbb::blocked_range<size_t>& r) {
                      RTCIntersectContext ctx;
                      rtcInitIntersectContext(&ctx);
                      for (size_t i = r.begin(); i < r.end(); ++i) {
                        const Vec3f o(pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
                        int votes = 0;
                        for (const Vec3f& d : dirs) {
                          int hits = 0;
                          float tnear = 0.f;
                          for (int guard = 0; guard < 4096; ++guard) {
                            RTCRayHit rh = makeRayHit(o, d, tnear);
                            rtcIntersect1(mesh.scene(), &ctx, &rh);
                            if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) break;
                            ++hits;
                            tnear = rh.ray.tfar * (1.f + 1e-6f) + 1e-7f;
                          }
                          votes += hits & 1;
                        }
                        out[i] = votes >= 2;
                      }
                    });
  return out;
}

std::vector<float> vertexAmbientOcclusion(const MatX3f& V, const MatX3i& F, int samples,
                                          float distance, uint64_t seed) {
  if (samples < 1) fail("ambient occlusion: samples must be >= 1, got ", samples);
  const EmbreeMesh mesh(V, F);
  const MatX3f N = vertexNormals(V, F);
  std::vector<float> ao(size_t(V.rows()), 1.f);
  tbb::parallel_for(tbb::blocked_range<Eigen::Index>(0, V.rows(), 256),
                    [&](const tbb::blocked_range<Eigen::Index>& r) {
                      RTCIntersectContext ctx;
                      rtcInitIntersectContext(&ctx);
                      for (Eigen::Index v = r.begin(); v < r.end(); ++v) {
                        const Vec3f n = N.row(v).transpose();
                        if (n.squaredNorm() == 0) continue;
                        const Vec3f o = Vec3f(V.row(v).transpose()) + 1e-5f * n;
                        int open = 0;
                        for (int s = 0; s < samples; ++s) {
                          uint64_t h = mix64(seed ^ mix64(uint64_t(v) * 131u + unsigned(s)));
                          if (!occluded(mesh.scene(), &ctx, o,
                                        cosineDirection(n, u01(h), u01(mix64(h))), distance))
                            ++open;
                        }
                        ao[size_t(v)] = float(open) / float(samples);
                      }
                    });
  return ao;
}

}  // namespace hvr
