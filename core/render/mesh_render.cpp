#include "core/render/mesh_render.h"

#include <embree3/rtcore.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <memory>

#include "core/base/error.h"
#include "core/base/random.h"
#include "core/geometry/embree_mesh.h"

namespace hvr {

Image renderMesh(const MatX3f& V, const MatX3i& F, const std::vector<uint8_t>& vertexBone,
                 const Camera& cam, const MeshRenderOptions& opt) {
  cam.validate();
  if (vertexBone.size() < size_t(V.rows()))
    fail("mesh render: vertex bone table shorter than the vertex count");
  const EmbreeMesh mesh(V, F);

  const MatX3f N = vertexNormals(V, F);
  const bool synth = opt.vertexAlbedo != nullptr;
  if (synth && opt.vertexAlbedo->rows() != V.rows())
    fail("mesh render: vertex albedo has ", opt.vertexAlbedo->rows(), " rows, expected ", V.rows());
  if (opt.vertexAO && opt.vertexAO->size() != size_t(V.rows()))
    fail("mesh render: vertex AO has ", opt.vertexAO->size(), " values, expected ", V.rows());

  const int W = cam.width, H = cam.height;
  Image img;
  img.width = W;
  img.height = H;
  for (const char* c : {"R", "G", "B", "A"}) img.add(c, PixelType::Half);
  img.add("Z", PixelType::Float);
  for (const char* c : {"N.X", "N.Y", "N.Z"}) img.add(c, PixelType::Half);
  img.add("bone", PixelType::UInt);
  float *AR = nullptr, *AG = nullptr, *AB = nullptr, *SY = nullptr, *SH = nullptr, *SL = nullptr;
  const bool key = synth && opt.keyLight != nullptr;
  if (key && !opt.vertexAO) fail("mesh render: a key light needs the per-vertex ambient occlusion");
  if (key && !(opt.keyWeight >= 0.f && opt.keyWeight <= 1.f))
    fail("mesh render: key light weight must be in [0, 1], got ", opt.keyWeight);
  if (synth) {
    for (const char* c : {"albedo.R", "albedo.G", "albedo.B", "shading.Y"})
      img.add(c, PixelType::Float);
    if (key) {
      for (const char* c : {"shadow.Y", "shading_lit.Y"}) img.add(c, PixelType::Float);
      for (const auto& g : opt.unshadowGroups)
        img.add("shading_without_" + g.name + ".Y", PixelType::Float);
    }
    AR = img.channels[9].data.data();
    AG = img.channels[10].data.data();
    AB = img.channels[11].data.data();
    SY = img.channels[12].data.data();
    if (key) {
      SH = img.channels[13].data.data();
      SL = img.channels[14].data.data();
    }
  }
  const Vec3f keyDir = key ? Vec3f(opt.keyLight->normalized()) : Vec3f::Zero();
  // Per counterfactual group: the mesh without the group's faces (for its shadow rays) and its
  // layer.
  std::vector<std::unique_ptr<EmbreeMesh>> groupMesh;
  std::vector<float*> groupShade;
  if (key) {
    for (const auto& g : opt.unshadowGroups) {
      for (int b : g.bones)
        if (b < 0 || b >= 255) fail("mesh render: unshadow group ", g.name, ": bone ", b);
      auto inGroup = [&](int v) {
        const int b = vertexBone[size_t(v)];
        return std::find(g.bones.begin(), g.bones.end(), b) != g.bones.end();
      };
      std::vector<int> keep;
      for (int f = 0; f < int(F.rows()); ++f)
        if (int(inGroup(F(f, 0))) + int(inGroup(F(f, 1))) + int(inGroup(F(f, 2))) < 2)
          keep.push_back(f);
      MatX3i Fg(Eigen::Index(keep.size()), 3);
      for (size_t k = 0; k < keep.size(); ++k) Fg.row(Eigen::Index(k)) = F.row(keep[k]);
      groupMesh.push_back(std::make_unique<EmbreeMesh>(V, Fg));
      groupShade.push_back(img.channels[15 + groupShade.size()].data.data());  // after shading_lit
    }
  }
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
          rh.ray.org_x[i] = o.x();
          rh.ray.org_y[i] = o.y();
          rh.ray.org_z[i] = o.z();
          rh.ray.dir_x[i] = d.x();
          rh.ray.dir_y[i] = d.y();
          rh.ray.dir_z[i] = d.z();
          rh.ray.tnear[i] = 0.f;
          rh.ray.tfar[i] = std::numeric_limits<float>::infinity();
          rh.ray.mask[i] = 0xffffffffu;
          rh.ray.time[i] = 0.f;
          rh.ray.id[i] = unsigned(i);
          rh.ray.flags[i] = 0;
          rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
          rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
        }
        rtcIntersect8(valid, mesh.scene(), &ctx, &rh);
        for (int i = 0; i < 8 && x0 + i < W; ++i) {
          const size_t p = size_t(y) * size_t(W) + size_t(x0 + i);
          if (rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) {
            R[p] = opt.background.x();
            G[p] = opt.background.y();
            B[p] = opt.background.z();
            A[p] = 0.f;
            Z[p] = std::numeric_limits<float>::infinity();
            BONE[p] = kNoBone;  // background: Z = +inf (OpenEXR)
            if (synth) {
              AR[p] = opt.background.x();
              AG[p] = opt.background.y();
              AB[p] = opt.background.z();
              SY[p] = 0.f;
              if (key) SH[p] = SL[p] = 0.f;
              for (float* c : groupShade) c[p] = 0.f;
            }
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
          const float lambert = std::max(0.f, -n.dot(dn));
          const Vec3f alb =
              synth ? Vec3f((w0 * opt.vertexAlbedo->row(i0) + u * opt.vertexAlbedo->row(i1) +
                             v * opt.vertexAlbedo->row(i2))
                                .transpose())
                    : opt.albedo;
          float shade, shadeLit = 0.f, shadow = 0.f;
          if (opt.vertexAO) {
            const auto& ao = *opt.vertexAO;
            const float a = w0 * ao[size_t(i0)] + u * ao[size_t(i1)] + v * ao[size_t(i2)];
            if (key) {
              const float keyLambert = std::max(0.f, n.dot(keyDir));
              const bool lit =
                  keyLambert > 0.f && !occluded(mesh.scene(), &ctx, hit + 1e-5f * n, keyDir,
                                                std::numeric_limits<float>::infinity());
              shadow = keyLambert > 0.f && !lit ? 1.f : 0.f;
              const float cam = (1.f - opt.keyWeight) * lambert;
              shade = a * (opt.ambient + (1.f - opt.ambient) * (cam + opt.keyWeight * keyLambert *
                                                                          (lit ? 1.f : 0.f)));
              shadeLit =
                  a * (opt.ambient + (1.f - opt.ambient) * (cam + opt.keyWeight * keyLambert));
              for (size_t g = 0; g < groupMesh.size(); ++g) {
                const bool litG =
                    lit ||
                    (keyLambert > 0.f && !occluded(groupMesh[g]->scene(), &ctx, hit + 1e-5f * n,
                                                   keyDir, std::numeric_limits<float>::infinity()));
                groupShade[g][p] = litG ? shadeLit : shade;
              }
            } else {
              shade = a * (opt.ambient + (1.f - opt.ambient) * lambert);
            }
          } else {
            // Ambient occlusion: cosine-weighted hemisphere, seeded by (seed, pixel).
            int unoccluded = 0;
            for (int s = 0; s < opt.aoSamples; ++s) {
              uint64_t h = mix64(opt.seed ^ mix64(p * 131u + unsigned(s)));
              if (!occluded(mesh.scene(), &ctx, hit + 1e-5f * n,
                            cosineDirection(n, u01(h), u01(mix64(h))), opt.aoDistance))
                ++unoccluded;
            }
            const float ao = opt.aoSamples > 0 ? float(unoccluded) / float(opt.aoSamples) : 1.f;
            shade = (0.15f + 0.85f * lambert) * (0.35f + 0.65f * ao);
          }
          R[p] = alb.x() * shade;
          G[p] = alb.y() * shade;
          B[p] = alb.z() * shade;
          if (synth) {
            AR[p] = alb.x();
            AG[p] = alb.y();
            AB[p] = alb.z();
            SY[p] = shade;
            if (key) {
              SH[p] = shadow;
              SL[p] = shadeLit;
            }
          }
          A[p] = 1.f;
          Z[p] = (cam.R * (hit) + cam.t).z();
          const Vec3f nc = cam.R * n;
          NX[p] = nc.x();
          NY[p] = nc.y();
          NZ[p] = nc.z();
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
