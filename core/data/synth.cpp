#include "core/data/synth.h"

#include <cmath>

#include "core/base/error.h"
#include "core/render/mesh_render.h"

namespace hvr {

namespace {
float smoothstep(float a, float b, float x) {
  const float t = std::clamp((x - a) / (b - a), 0.f, 1.f);
  return t * t * (3 - 2 * t);
}
}  // namespace

MatX3f proceduralAlbedo(const HandModel& hd) {
  const MatX3f& V = hd.v_template;
  const MatX3f N = vertexNormals(V, hd.faces);
  const MatX3f J = hd.J_regressor * V;
  const std::vector<uint8_t> bone = argmaxBones(hd.weights);
  auto j = [&](int k) { return Vec3f(J.row(k).transpose()); };
  // Palm normal: (index MCP - wrist) x (pinky MCP - wrist) for a right hand, mirrored for a left
  // one.
  Vec3f palm = (j(1) - j(0)).cross(j(7) - j(0)).normalized();
  if (hd.side == Side::Left) palm = -palm;
  const Vec3f along = (j(4) - j(0)).normalized();  // wrist -> middle MCP
  const Vec3f back(0.70f, 0.49f, 0.40f), front(0.88f, 0.65f, 0.56f), nail(0.95f, 0.80f, 0.78f);
  // tip_ids: thumb, index, middle, ring, pinky; distal joints of those fingers in MANO order.
  const int distalJoint[5] = {15, 3, 6, 12, 9};
  MatX3f A(V.rows(), 3);
  for (Eigen::Index v = 0; v < V.rows(); ++v) {
    const Vec3f p = V.row(v).transpose(), n = N.row(v).transpose();
    const int k = bone[size_t(v)];
    const float side = n.dot(palm);  // > 0: palm side
    Vec3f c = back + (front - back) * smoothstep(-0.35f, 0.35f, side);
    float dark = 0.f;
    // Flexion creases at every finger joint (the joint plane across the bone), palm side.
    for (int jj = 1; jj < 16; ++jj) {
      const int par = hd.parents[size_t(jj)];
      if (k != jj && k != par) continue;
      const Vec3f axis = (j(jj) - j(par)).normalized();
      const float d = (p - j(jj)).dot(axis), r = (p - j(jj)).norm();
      if (r > 0.02f) continue;
      dark = std::max(
          dark, 0.35f * std::exp(-(d * d) / (0.0011f * 0.0011f)) * smoothstep(0.1f, 0.4f, side));
    }
    // Two palm lines across the palm, towards the wrist from the finger roots.
    if (k == 0)
      for (float off : {0.012f, 0.028f}) {
        const float d =
            (p - j(4)).dot(along) + off + 0.004f * std::sin(120.f * p.dot(palm.cross(along)));
        dark = std::max(
            dark, 0.3f * std::exp(-(d * d) / (0.0012f * 0.0012f)) * smoothstep(0.3f, 0.6f, side));
      }
    c *= 1.f - dark;
    // Nails: the back of each distal segment's outer half.
    for (int fi = 0; fi < 5; ++fi) {
      const int dj = distalJoint[fi];
      if (k != dj) continue;
      const Vec3f tip = V.row(hd.tip_ids[size_t(fi)]).transpose();
      const Vec3f ax = tip - j(dj);
      const float u = (p - j(dj)).dot(ax) / std::max(ax.squaredNorm(), 1e-12f);
      const float m = smoothstep(0.3f, 0.45f, u) * smoothstep(0.35f, 0.6f, -side);
      c = c + (nail - c) * m;
    }
    // Faint mottling.
    c *= 1.f + 0.04f * std::sin(210.f * p.x() + 1.3f) * std::sin(170.f * p.y() + 0.7f) *
                   std::sin(190.f * p.z());
    A.row(v) = c.cwiseMax(0.f).cwiseMin(1.f).transpose();
  }
  return A;
}

Vec3f synthKeyLight(const HandModel& hd, const SynthOptions& o) {
  const MatX3f J = hd.J_regressor * hd.v_template;
  auto j = [&](int k) { return Vec3f(J.row(k).transpose()); };
  Vec3f palm = (j(1) - j(0)).cross(j(7) - j(0)).normalized();  // as proceduralAlbedo
  if (hd.side == Side::Left) palm = -palm;
  const Vec3f along = (j(4) - j(0)).normalized();
  Vec3f thumbward = j(1) - j(7);
  thumbward = (thumbward - thumbward.dot(along) * along).normalized();
  const Vec3f d = o.keyPalm * palm + o.keyThumbward * thumbward + o.keyAlong * along;
  if (!(d.norm() > 0.f))
    fail("synthetic key light: the direction mix (", o.keyPalm, ", ", o.keyThumbward, ", ",
         o.keyAlong, ") is zero");
  return d.normalized();
}

Image renderSynthFrame(const HandModel& hd, const MatX3f& albedo, const InterHandFrame& f,
                       const SynthOptions& o) {
  Eigen::Matrix<float, 16, 3, Eigen::RowMajor> P;
  P.row(0) = f.input.root.transpose();
  for (int k = 0; k < 15; ++k)
    for (int c = 0; c < 3; ++c)
      P(k + 1, c) = f.input.pose45[3 * k + c] + (f.input.poseHasOffset ? 0.f : o.poseOffset);
  HandOutput ho = forwardHand(hd, P, Eigen::VectorXf::Zero(hd.numBetas()), Vec3f::Zero());
  MatX3f V = ho.vertices;
  MatX3i F = hd.faces;
  MatX3f A = albedo;
  sealMesh(hd.seal_loop, &V, &F);
  if (V.rows() > A.rows()) {  // the seal vertex: the mean albedo of the wrist loop
    Vec3f m = Vec3f::Zero();
    for (int i : hd.seal_loop) m += A.row(i).transpose();
    A.conservativeResize(V.rows(), 3);
    A.row(V.rows() - 1) = (m / float(std::max<size_t>(1, hd.seal_loop.size()))).transpose();
  }
  // Network frame (centred on the posed centre joint, x scale) + Th = camera frame; back to metres.
  const Vec3f c = ho.joints.row(o.centerJoint).transpose();
  V = ((((V.rowwise() - c.transpose()) * o.scale).rowwise() + f.params.Th.transpose()) / o.scale)
          .eval();
  const std::vector<float> ao = vertexAmbientOcclusion(V, F, o.aoSamples, o.aoDistance, 0);
  std::vector<uint8_t> bones = argmaxBones(hd.weights);
  bones.resize(size_t(V.rows()), 0);
  const Camera cam = f.imageCamera();
  MeshRenderOptions ro;
  ro.vertexAlbedo = &A;
  ro.vertexAO = &ao;
  ro.ambient = o.ambient;
  // The key light turns with the root (G_0's rotation); the network-frame shift and scale keep
  // directions.
  // (Scene coordinates are the camera's: imageCamera() has R = I, t = 0.)
  const Vec3f key = o.keyInCamera
                        ? Vec3f(o.keyCamera.normalized())
                        : Vec3f(ho.transforms[0].topLeftCorner<3, 3>() * synthKeyLight(hd, o));
  if (o.keyWeight > 0.f) {
    ro.keyLight = &key;
    ro.keyWeight = o.keyWeight;
    ro.unshadowGroups = o.unshadowGroups;
  }
  return renderMesh(V, F, bones, cam, ro);
}

namespace {
// Crop pixel (x, y) -> full-image position (section 10.2).
Eigen::Vector2f cropSource(const InterHandFrame& f, int size, int x, int y) {
  const float inv = 1.f / f.cropScale;
  return {(float(x) - 0.5f * float(size)) * inv + f.cropCenter.x(),
          (float(y) - 0.5f * float(size)) * inv + f.cropCenter.y()};
}
}  // namespace

std::vector<float> cropImage(const Image8& im, const InterHandFrame& f, int size, int channels) {
  std::vector<float> out(size_t(size) * size_t(size) * size_t(channels), 0.f);
  for (int y = 0; y < size; ++y)
    for (int x = 0; x < size; ++x) {
      const Eigen::Vector2f src = cropSource(f, size, x, y);
      const float sx = src.x(), sy = src.y();
      const int x0 = int(std::floor(sx)), y0 = int(std::floor(sy));
      const float fx = sx - float(x0), fy = sy - float(y0);
      for (int c = 0; c < channels; ++c) {
        float acc = 0;
        for (int dy = 0; dy < 2; ++dy)
          for (int dx = 0; dx < 2; ++dx) {
            const int xi = x0 + dx, yi = y0 + dy;
            if (xi < 0 || yi < 0 || xi >= im.width || yi >= im.height) continue;
            acc += (dx ? fx : 1 - fx) * (dy ? fy : 1 - fy) * float(im.at(xi, yi, c));
          }
        out[(size_t(y) * size_t(size) + size_t(x)) * size_t(channels) + size_t(c)] = acc / 255.f;
      }
    }
  return out;
}

std::vector<float> cropLabels(const Image8& im, const InterHandFrame& f, int size, float outside) {
  std::vector<float> out(size_t(size) * size_t(size), outside);
  for (int y = 0; y < size; ++y)
    for (int x = 0; x < size; ++x) {
      const Eigen::Vector2f src = cropSource(f, size, x, y);
      const int sx = int(std::lround(src.x())), sy = int(std::lround(src.y()));
      if (sx >= 0 && sy >= 0 && sx < im.width && sy < im.height)
        out[size_t(y) * size_t(size) + size_t(x)] = float(im.at(sx, sy, 0));
    }
  return out;
}

}  // namespace hvr
