// libFuzzer target: the JSON inputs a user or client hands to hvr: pose and camera files.
#include <cstddef>
#include <cstdint>
#include <string>

#include "core/base/error.h"
#include "core/geometry/camera.h"
#include "core/hand/pose.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  try {
    hvr::HandPose p = hvr::HandPose::fromJson(text, "fuzz pose");
    p.validate();
  } catch (const hvr::Error&) {}
  try {
    hvr::Camera c = hvr::Camera::fromJson(text, "fuzz camera");
    hvr::Vec3f o, d;
    c.ray(0.f, 0.f, &o, &d);
    hvr::Camera::fromJson(c.toJson(), "fuzz camera again");
  } catch (const hvr::Error&) {}
  return 0;
}
