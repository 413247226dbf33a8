// A committed Embree triangle scene over (V,3) vertices and (F,3) faces, released on destruction.
// Shared by the mesh preview and the neural renderer's proxy normals.
#pragma once
#include <embree3/rtcore.h>
#include <tbb/task_arena.h>

#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <vector>

#include "core/base/error.h"
#include "core/base/types.h"

namespace hvr {

// A single ray o + t d, t in [tnear, tfar], with no hit recorded yet (the input of rtcIntersect1).
inline RTCRayHit makeRayHit(const Vec3f& o, const Vec3f& d, float tnear,
                            float tfar = std::numeric_limits<float>::infinity()) {
  RTCRayHit rh;
  rh.ray.org_x = o.x();
  rh.ray.org_y = o.y();
  rh.ray.org_z = o.z();
  rh.ray.dir_x = d.x();
  rh.ray.dir_y = d.y();
  rh.ray.dir_z = d.z();
  rh.ray.tnear = tnear;
  rh.ray.tfar = tfar;
  rh.ray.mask = ~0u;
  rh.ray.flags = 0;
  rh.ray.time = 0;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  return rh;
}

// One Embree device for the process (creating one costs ~10 ms: CPU detection, allocator, threads),
// with the default configuration: "threads=N" would cap the whole process's TBB.
inline RTCDevice sharedEmbreeDevice() {
  static RTCDevice d = [] {
    RTCDevice dev = rtcNewDevice("");
    if (!dev) fail("Embree: cannot create a device (error ", int(rtcGetDeviceError(nullptr)), ")");
    return dev;
  }();
  return d;
}

class EmbreeMesh {
 public:
  // refittable: a dynamic scene whose tree is kept and refitted by refit() (same faces, new
  // vertices).
  EmbreeMesh(const MatX3f& V, const MatX3i& F, bool refittable = false) : vertices_(V.rows()) {
    device_ = sharedEmbreeDevice();
    rtcRetainDevice(device_);
    scene_ = rtcNewScene(device_);
    // The context filter: ProxyShell::intervals collects every crossing of a ray in one traversal.
    rtcSetSceneFlags(scene_, RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION |
                                 (refittable ? RTC_SCENE_FLAG_DYNAMIC : RTC_SCENE_FLAG_NONE));
    rtcSetSceneBuildQuality(
        scene_,
        RTC_BUILD_QUALITY_LOW);  // Morton build: a per-frame scene traced by a few thousand rays
    geom_ = rtcNewGeometry(device_, RTC_GEOMETRY_TYPE_TRIANGLE);
    if (refittable) rtcSetGeometryBuildQuality(geom_, RTC_BUILD_QUALITY_REFIT);
    vb_ = static_cast<float*>(rtcSetNewGeometryBuffer(
        geom_, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), size_t(V.rows())));
    unsigned* ib = static_cast<unsigned*>(rtcSetNewGeometryBuffer(
        geom_, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), size_t(F.rows())));
    std::memcpy(vb_, V.data(), sizeof(float) * 3 * size_t(V.rows()));
    for (Eigen::Index i = 0; i < F.size(); ++i) ib[i] = unsigned(F.data()[i]);
    rtcCommitGeometry(geom_);
    rtcAttachGeometry(scene_, geom_);
    commit();
  }
  ~EmbreeMesh() {
    rtcReleaseGeometry(geom_);
    rtcReleaseScene(scene_);
    rtcReleaseDevice(device_);
  }
  EmbreeMesh(const EmbreeMesh&) = delete;
  EmbreeMesh& operator=(const EmbreeMesh&) = delete;
  RTCScene scene() const { return scene_; }
  // New vertex positions for a refittable mesh: the tree keeps its topology, its boxes are
  // recomputed (about a tenth of a build for the 37k-face proxy). Not while another thread traces
  // the scene.
  void refit(const MatX3f& V) {
    if (V.rows() != vertices_)
      fail("EmbreeMesh::refit: ", V.rows(), " vertices, the mesh has ", vertices_);
    std::memcpy(vb_, V.data(), sizeof(float) * 3 * size_t(V.rows()));
    rtcUpdateGeometryBuffer(geom_, RTC_BUFFER_TYPE_VERTEX, 0);
    rtcCommitGeometry(geom_);
    commit();
  }

 private:
  void commit() {
    // Built on one thread: Embree's parallel builders gave BVHs whose hit order at shared edges
    // depended on the calling TBB arena, and the proxy shell's crossings (and so fast-mode images)
    // with them.
    tbb::task_arena serial(1);
    serial.execute([&] { rtcCommitScene(scene_); });
  }
  RTCDevice device_ = nullptr;
  RTCScene scene_ = nullptr;
  RTCGeometry geom_ = nullptr;
  float* vb_ = nullptr;
  Eigen::Index vertices_ = 0;
};

// Refittable scenes over one mesh topology (an avatar's sealed proxy), every one built once over
// the same canonical vertices and then refitted to each pose: a pose's scene costs a refit instead
// of a build, and since every tree has the canonical topology, what a scene traces depends on the
// vertices it was refitted to only (same request, same bytes, whatever was rendered before). A
// released scene returns to the pool (at most kKeep are kept); meshes of another topology get a
// scene of their own.
class RefitScenePool : public std::enable_shared_from_this<RefitScenePool> {
 public:
  static constexpr size_t kKeep = 8;
  // canonical: the vertices that fix the trees (the first call's; later calls must pass the same
  // faces).
  RefitScenePool(MatX3f canonical, MatX3i faces)
      : canonical_(std::move(canonical)), faces_(std::move(faces)) {}
  std::shared_ptr<const EmbreeMesh> acquire(const MatX3f& V, const MatX3i& F) {
    if (V.rows() != canonical_.rows() || F.rows() != faces_.rows() ||
        std::memcmp(F.data(), faces_.data(), sizeof(int) * size_t(F.size())) != 0)
      return std::make_shared<const EmbreeMesh>(V, F);
    std::unique_ptr<EmbreeMesh> m;
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (!free_.empty()) {
        m = std::move(free_.back());
        free_.pop_back();
      }
    }
    if (!m) m = std::make_unique<EmbreeMesh>(canonical_, faces_, true);
    m->refit(V);
    std::weak_ptr<RefitScenePool> home = weak_from_this();
    return std::shared_ptr<const EmbreeMesh>(m.release(), [home](const EmbreeMesh* p) {
      std::unique_ptr<EmbreeMesh> back(const_cast<EmbreeMesh*>(p));
      if (auto pool = home.lock()) {
        std::lock_guard<std::mutex> lock(pool->mu_);
        if (pool->free_.size() < kKeep) pool->free_.push_back(std::move(back));
      }
    });
  }

 private:
  const MatX3f canonical_;
  const MatX3i faces_;
  std::mutex mu_;
  std::vector<std::unique_ptr<EmbreeMesh>> free_;
};

}  // namespace hvr
