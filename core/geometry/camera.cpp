#include "core/geometry/camera.h"

#include <cmath>
#include <nlohmann/json.hpp>

#include "core/base/error.h"
#include "core/base/json.h"

namespace hvr {

void Camera::validate() const {
  const float v[4] = {fx, fy, cx, cy};
  const char* n[4] = {"fx", "fy", "cx", "cy"};
  for (int i = 0; i < 4; ++i)
    if (!std::isfinite(v[i]))
      fail("camera: field '", n[i], "' is ", v[i], ", expected a finite number");
  if (!(fx > 0)) fail("camera: field 'fx' is ", fx, ", expected > 0");
  if (!(fy > 0)) fail("camera: field 'fy' is ", fy, ", expected > 0");
  if (width < 1 || width > kMaxImageSide)
    fail("camera: field 'width' is ", width, ", expected 1..", kMaxImageSide);
  if (height < 1 || height > kMaxImageSide)
    fail("camera: field 'height' is ", height, ", expected 1..", kMaxImageSide);
  if (!R.allFinite() || !t.allFinite()) fail("camera: fields 'R' and 't' must be finite");
  for (int i = 0; i < 3; ++i)
    if (std::abs(t[i]) > kMaxTranslationM)
      fail("camera: field 't'[", i, "] is ", t[i], " m, expected |t| <= ", kMaxTranslationM, " m");
  float orth = (R * R.transpose() - Mat3f::Identity()).cwiseAbs().maxCoeff();
  if (orth > 1e-3f)
    fail("camera: field 'R' is not a rotation (|R R^T - I| = ", orth, ", expected < 1e-3)");
  if (R.determinant() < 0)
    fail("camera: field 'R' has determinant ", R.determinant(), ", expected +1");
}

void Camera::ray(float u, float v, Vec3f* origin, Vec3f* dir) const {
  Vec3f dc((u - cx) / fx, (v - cy) / fy, 1.f);
  *origin = -R.transpose() * t;
  *dir = R.transpose() * dc;
}

Eigen::Vector2f Camera::project(const Vec3f& w) const {
  Vec3f c = R * w + t;
  return {fx * c.x() / c.z() + cx, fy * c.y() / c.z() + cy};
}

Camera Camera::fromJson(const std::string& text, const std::string& what) {
  const nlohmann::json j = parseJsonObject(text, what);
  Camera c;
  auto num = [&](const char* k, float* out) {
    if (!j.contains(k)) fail(what, ": missing field '", k, "'");
    if (!j[k].is_number()) fail(what, ": field '", k, "' is ", j[k].dump(), ", expected a number");
    *out = j[k].get<float>();
  };
  auto integer = [&](const char* k, int* out) {
    if (!j.contains(k)) return;
    if (!j[k].is_number_integer())
      fail(what, ": field '", k, "' is ", j[k].dump(), ", expected an integer");
    int64_t v = j[k].get<int64_t>();
    if (v < 1 || v > kMaxImageSide)
      fail(what, ": field '", k, "' is ", v, ", expected 1..", kMaxImageSide);
    *out = int(v);
  };
  num("fx", &c.fx);
  num("fy", &c.fy);
  num("cx", &c.cx);
  num("cy", &c.cy);
  integer("width", &c.width);
  integer("height", &c.height);
  if (j.contains("R")) {
    auto& r = j["R"];
    if (!r.is_array() || r.size() != 3) fail(what, ": field 'R' must be a 3x3 array of rows");
    for (int i = 0; i < 3; ++i) {
      if (!r[i].is_array() || r[i].size() != 3)
        fail(what, ": field 'R'[", i, "] must have 3 numbers");
      for (int k = 0; k < 3; ++k) {
        if (!r[i][k].is_number()) fail(what, ": field 'R'[", i, "][", k, "] is not a number");
        c.R(i, k) = r[i][k].get<float>();
      }
    }
  }
  if (j.contains("t")) {
    auto& t = j["t"];
    if (!t.is_array() || t.size() != 3)
      fail(what, ": field 't' has ", t.is_array() ? t.size() : 0, " entries, expected 3");
    for (int i = 0; i < 3; ++i) {
      if (!t[i].is_number()) fail(what, ": field 't'[", i, "] is not a number");
      c.t[i] = t[i].get<float>();
    }
  }
  for (auto& [k, v] : j.items())
    if (k != "fx" && k != "fy" && k != "cx" && k != "cy" && k != "width" && k != "height" &&
        k != "R" && k != "t" && k != "comment")
      fail(what, ": unknown field '", k, "' (expected fx, fy, cx, cy, width, height, R, t)");
  c.validate();
  return c;
}

Camera Camera::load(const std::string& path) {
  return fromJson(readTextFile(path, "camera file"), path);
}

std::string Camera::toJson() const {
  nlohmann::json j;
  j["fx"] = fx;
  j["fy"] = fy;
  j["cx"] = cx;
  j["cy"] = cy;
  j["width"] = width;
  j["height"] = height;
  j["R"] = {{R(0, 0), R(0, 1), R(0, 2)}, {R(1, 0), R(1, 1), R(1, 2)}, {R(2, 0), R(2, 1), R(2, 2)}};
  j["t"] = {t.x(), t.y(), t.z()};
  return j.dump();
}

Camera Camera::frame(const Camera& base, const MatX3f& points, int size, float scale) {
  float x0 = 1e30f, y0 = 1e30f, x1 = -1e30f, y1 = -1e30f;
  for (Eigen::Index i = 0; i < points.rows(); ++i) {
    Vec3f c = base.R * points.row(i).transpose() + base.t;
    if (!(c.z() > 1e-6f)) fail("camera framing: the hand is behind the camera (depth ", c.z(), ")");
    Eigen::Vector2f p = base.project(points.row(i).transpose());
    x0 = std::min(x0, p.x());
    x1 = std::max(x1, p.x());
    y0 = std::min(y0, p.y());
    y1 = std::max(y1, p.y());
  }
  float side = std::max(x1 - x0, y1 - y0);
  if (!(side > 0)) fail("camera framing: the hand projects to an empty box");
  float s = float(size) / (scale * side);
  Camera c = base;
  c.width = c.height = size;
  c.fx = s * base.fx;
  c.fy = s * base.fy;
  c.cx = s * (base.cx - 0.5f * (x0 + x1)) + 0.5f * float(size);
  c.cy = s * (base.cy - 0.5f * (y0 + y1)) + 0.5f * float(size);
  return c;
}

Camera Camera::lookAtPoints(const MatX3f& points, int size, float distance) {
  Vec3f centre = 0.5f * (points.colwise().minCoeff() + points.colwise().maxCoeff()).transpose();
  Camera base;
  base.fx = base.fy = 1000.f;
  base.cx = base.cy = 0.f;
  base.R = Mat3f::Identity();
  base.t = Vec3f(0, 0, distance) - centre;
  return frame(base, points, size);
}

}  // namespace hvr
