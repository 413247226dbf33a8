// A committed Embree triangle scene over (V,3) vertices and (F,3) faces, released on destruction.
// Shared by the mesh preview and the neural renderer's proxy normals.
#pragma once
#include <embree3/rtcore.h>
#include <tbb/task_arena.h>

#include <cstring>
#include <limits>

#include "core/error.h"
#include "core/hand_model.h"

namespace hvr {

// A single ray o + t d, t in [tnear, tfar], with no hit recorded yet (the input of rtcIntersect1).
inline RTCRayHit makeRayHit(const Vec3f& o, const Vec3f& d, float tnear, float tfar = std::numeric_limits<float>::infinity()) {
  RTCRayHit rh;
  rh.ray.org_x = o.x(); rh.ray.org_y = o.y(); rh.ray.org_z = o.z();
  rh.ray.dir_x = d.x(); rh.ray.dir_y = d.y(); rh.ray.dir_z = d.z();
  rh.ray.tnear = tnear; rh.ray.tfar = tfar;
  rh.ray.mask = ~0u; rh.ray.flags = 0; rh.ray.time = 0;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
  return rh;
}

// One Embree device for the process (creating one costs ~10 ms: CPU detection, allocator, threads), with
// the default configuration: "threads=N" would cap the whole process's TBB.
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
  EmbreeMesh(const MatX3f& V, const MatX3i& F) {
    device_ = sharedEmbreeDevice();
    rtcRetainDevice(device_);
    scene_ = rtcNewScene(device_);
    rtcSetSceneBuildQuality(scene_, RTC_BUILD_QUALITY_LOW);  // Morton build: a per-frame scene traced by a few thousand rays
    RTCGeometry g = rtcNewGeometry(device_, RTC_GEOMETRY_TYPE_TRIANGLE);
    float* vb = static_cast<float*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), size_t(V.rows())));
    unsigned* ib = static_cast<unsigned*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), size_t(F.rows())));
    std::memcpy(vb, V.data(), sizeof(float) * 3 * size_t(V.rows()));
    for (Eigen::Index i = 0; i < F.size(); ++i) ib[i] = unsigned(F.data()[i]);
    rtcCommitGeometry(g);
    rtcAttachGeometry(scene_, g);
    rtcReleaseGeometry(g);
    // Built on one thread: Embree's parallel builders gave BVHs whose hit order at shared edges depended
    // on the calling TBB arena, and the proxy shell's crossings (and so fast-mode images) with them.
    tbb::task_arena serial(1);
    serial.execute([&] { rtcCommitScene(scene_); });
  }
  ~EmbreeMesh() {
    rtcReleaseScene(scene_);
    rtcReleaseDevice(device_);
  }
  EmbreeMesh(const EmbreeMesh&) = delete;
  EmbreeMesh& operator=(const EmbreeMesh&) = delete;
  RTCScene scene() const { return scene_; }

 private:
  RTCDevice device_ = nullptr;
  RTCScene scene_ = nullptr;
};

}  // namespace hvr
