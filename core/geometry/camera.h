// Pinhole camera: intrinsics in pixels (u = column, v = row) and a world->camera rigid transform
// X_cam = R X_world + t (OpenCV axes: x right, y down, z forward). JSON format in docs/formats.md.
#pragma once
#include <string>

#include "core/base/types.h"

namespace hvr {

constexpr int kMaxImageSide = 8192;
// Largest camera or hand translation accepted, in metres: further away, float rays lose every digit
// of the hand (and Embree's ray validity checks fail); finite JSON values beyond it are refused by
// name.
constexpr float kMaxTranslationM = 1000.f;

struct Camera {
  float fx = 0, fy = 0, cx = 0, cy = 0;
  int width = 256, height = 256;
  Mat3f R = Mat3f::Identity();
  Vec3f t = Vec3f::Zero();

  void validate() const;
  // The intrinsic matrix [fx 0 cx; 0 fy cy; 0 0 1].
  Mat3f K() const {
    Mat3f k;
    k << fx, 0, cx, 0, fy, cy, 0, 0, 1;
    return k;
  }
  // Ray through integer pixel (u, v) (no +0.5, as the reference): direction with camera z = 1.
  void ray(float u, float v, Vec3f* origin, Vec3f* dir) const;
  Eigen::Vector2f project(const Vec3f& world) const;

  static Camera fromJson(const std::string& text, const std::string& what = "camera");
  static Camera load(const std::string& path);
  std::string toJson() const;

  // Square crop 1.3x around the projection of `points` seen by `base`, resampled to size x size;
  // intrinsics follow the reference crop (f' = s f, c' = s (c - c_box) + size/2).
  static Camera frame(const Camera& base, const MatX3f& points, int size = 256, float scale = 1.3f);
  // A default viewer: looks at the centre of `points` from `distance` metres along +z of the world.
  static Camera lookAtPoints(const MatX3f& points, int size = 256, float distance = 0.5f);
};

}  // namespace hvr
