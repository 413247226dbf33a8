#include "core/data/interhand.h"

#include <Eigen/Geometry>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>

#include "core/base/error.h"

namespace hvr {

namespace {
nlohmann::json readJson(const std::string& path) {
  std::ifstream f(path);
  if (!f) fail("InterHand: cannot open '", path, "'");
  try {
    return nlohmann::json::parse(f);
  } catch (const std::exception& e) {
    fail(path, ": not valid JSON: ", e.what());
  }
}
// A fixed-length list of numbers from an annotation, or a clear error naming the field and both
// lengths.
std::vector<float> numbers(const nlohmann::json& j, size_t n, const std::string& file,
                           const char* field) {
  auto v = j.get<std::vector<float>>();
  if (v.size() < n) fail(file, ": '", field, "' has ", v.size(), " values, expected ", n);
  return v;
}
Vec3f aaOf(const Mat3f& R) {
  Eigen::AngleAxisf aa(R);
  return aa.axis() * aa.angle();
}
std::vector<InterHandFrame> interHandFramesUnchecked(
    const InterHandOptions& o, const HandModel& mano, const nlohmann::json& data,
    const nlohmann::json& cams, const nlohmann::json& j3d, const nlohmann::json& mano_j,
    const std::string& pre);
}  // namespace

std::vector<InterHandFrame> loadInterHand(const InterHandOptions& o, const HandModel& mano) {
  const std::string pre = o.annotations + "/InterHand2.6M_" + o.split + "_";
  return interHandFrames(o, mano, readJson(pre + "data.json"), readJson(pre + "camera.json"),
                         readJson(pre + "joint_3d.json"), readJson(pre + "MANO_NeuralAnnot.json"),
                         pre + "*.json");
}

std::vector<InterHandFrame> interHandFrames(const InterHandOptions& o, const HandModel& mano,
                                            const nlohmann::json& data, const nlohmann::json& cams,
                                            const nlohmann::json& j3d, const nlohmann::json& mano_j,
                                            const std::string& pre) {
  if (o.size < 8 || o.size > 8192) fail("InterHand: crop size ", o.size, ", expected 8..8192");
  if (mano.hands_mean.size() != 45)
    fail("InterHand: the MANO model has ", mano.hands_mean.size(),
         " hands_mean values, expected 45 (import your MANO_RIGHT.pkl with hvr import mano)");
  try {
    return interHandFramesUnchecked(o, mano, data, cams, j3d, mano_j, pre);
  } catch (const nlohmann::json::exception&
               e) {  // a missing field or a wrong type, named by the library
    fail(pre, ": ", e.what());
  }
}

namespace {
std::vector<InterHandFrame> interHandFramesUnchecked(
    const InterHandOptions& o, const HandModel& mano, const nlohmann::json& data,
    const nlohmann::json& cams, const nlohmann::json& j3d, const nlohmann::json& mano_j,
    const std::string& pre) {
  std::map<int64_t, nlohmann::json> images;
  for (auto& im : data.at("images")) images[im.at("id").get<int64_t>()] = im;
  std::vector<InterHandFrame> out;
  int kept = 0;
  for (auto& an : data.at("annotations")) {
    const int64_t iid = an.at("image_id").get<int64_t>();
    if (!images.count(iid)) fail(pre, "data.json: annotation for unknown image id ", iid);
    const auto& im = images[iid];
    const std::string file = im.at("file_name").get<std::string>();
    if (!o.subject.empty() && file.find(o.subject) == std::string::npos) continue;
    const std::string handType = an.value("hand_type", std::string());
    const bool isLeft = handType == "left";
    if (!((handType == "right" && o.right) || (isLeft && o.left))) continue;
    const char* hand = isLeft ? "left" : "right";
    const std::string cap = std::to_string(im.at("capture").get<int64_t>()),
                      cam = im.at("camera").get<std::string>();
    const std::string fidx = std::to_string(im.at("frame_idx").get<int64_t>());
    if (!o.camera.empty() && cam != o.camera) continue;
    if (!mano_j.contains(cap) || !mano_j[cap].contains(fidx) || !mano_j[cap][fidx].contains(hand) ||
        mano_j[cap][fidx][hand].is_null())
      continue;
    if (kept++ % std::max(1, o.every)) continue;
    const auto& mp = mano_j[cap][fidx][hand];
    auto pose = mp.at("pose").get<std::vector<float>>();
    auto shape = mp.at("shape").get<std::vector<float>>();
    if (pose.size() != 48) fail(file, ": MANO pose has ", pose.size(), " values, expected 48");
    const auto& c = cams.at(cap);
    Mat3f camrot;
    auto cr = c.at("camrot").at(cam);
    for (int i = 0; i < 3; ++i)
      for (int k = 0; k < 3; ++k) camrot(i, k) = cr.at(size_t(i)).at(size_t(k)).get<float>();
    const auto cp = numbers(c.at("campos").at(cam), 3, file, "campos");
    const auto focal = numbers(c.at("focal").at(cam), 2, file, "focal");
    const auto pp = numbers(c.at("princpt").at(cam), 2, file, "princpt");
    const Vec3f campos(cp[0], cp[1], cp[2]);
    // Pose conventions: flat-relative = mean-relative + hands_mean (the left one mirrored); root
    // into the camera.
    InterHandFrame f;
    f.fileName = file;
    f.imageId = iid;
    f.side = isLeft ? Side::Left : Side::Right;
    for (int i = 0; i < 45; ++i)
      f.input.pose45[i] =
          pose[size_t(3 + i)] + (isLeft && i % 3 != 0 ? -mano.hands_mean[i] : mano.hands_mean[i]);
    const Mat3f Rw = rodrigues(Vec3f(pose[0], pose[1], pose[2]), 0.f);
    f.input.root = aaOf(camrot * Rw);
    // Original MANO with betas and the un-offset pose, centred on joint 4, x scale (frame N); a
    // left hand as the mirror image of the right model in the mirrored pose.
    const FrameInput geo = isLeft ? mirrorInput(f.input) : f.input;
    Eigen::Matrix<float, 16, 3, Eigen::RowMajor> P;
    P.row(0) = geo.root.transpose();
    for (int j = 0; j < 15; ++j)
      P.row(j + 1) << geo.pose45[3 * j], geo.pose45[3 * j + 1], geo.pose45[3 * j + 2];
    Eigen::VectorXf b = Eigen::VectorXf::Zero(mano.numBetas());
    for (int i = 0; i < std::min<int>(int(shape.size()), mano.numBetas()); ++i)
      b[i] = shape[size_t(i)];
    HandOutput ho = forwardHand(mano, P, b, Vec3f::Zero());
    const Vec3f c4 = ho.joints.row(4).transpose();
    MatX3f V = ho.vertices;
    MatX3i F = mano.faces;
    sealMesh(mano.seal_loop, &V, &F);
    V = ((V.rowwise() - c4.transpose()) * o.scale).eval();
    Vec3f wristN = (Vec3f(ho.joints.row(0)) - c4) * o.scale;
    if (isLeft) {
      V.col(0) *= -1.f;
      wristN.x() = -wristN.x();
    }
    // Th from InterHand's wrist (row 20 of the 42 joints for the right hand, 41 for the left), mm
    // -> camera -> network units.
    const auto wc = numbers(j3d.at(cap).at(fidx).at("world_coord").at(isLeft ? 41 : 20), 3, file,
                            isLeft ? "world_coord[41]" : "world_coord[20]");
    const Vec3f wristCam = camrot * (Vec3f(wc[0], wc[1], wc[2]) - campos) * (o.scale / 1000.f);
    f.params.Th = wristCam - wristN;
    f.params.rayBox = std::make_pair(
        Vec3f(V.colwise().minCoeff().transpose()) - Vec3f::Constant(0.01f) + f.params.Th,
        Vec3f(V.colwise().maxCoeff().transpose()) + Vec3f::Constant(0.01f) + f.params.Th);
    // Crop: sanitised bbox, squared about its centre, x1.3 -> size x size.
    const float W = im.at("width").get<float>(), H = im.at("height").get<float>();
    const auto bb = numbers(an.at("bbox"), 4, file, "bbox");
    float x1 = std::max(0.f, bb[0]), y1 = std::max(0.f, bb[1]);
    float x2 = std::min(W - 1, x1 + std::max(0.f, bb[2] - 1)),
          y2 = std::min(H - 1, y1 + std::max(0.f, bb[3] - 1));
    if (!(x2 > x1 && y2 > y1)) continue;  // the reference drops degenerate boxes
    const float bw = x2 - x1, bh = y2 - y1, cx = x1 + 0.5f * bw, cy = y1 + 0.5f * bh,
                side = std::max(bw, bh);
    const float s = float(o.size) / (1.3f * side);
    f.params.cam.K << s * focal[0], 0, s * (pp[0] - cx) + 0.5f * float(o.size), 0, s * focal[1],
        s * (pp[1] - cy) + 0.5f * float(o.size), 0, 0, 1;
    f.params.cam.width = f.params.cam.height = o.size;
    f.imageK << focal[0], 0, pp[0], 0, focal[1], pp[1], 0, 0, 1;
    if (!(W >= 1 && W <= 100000 && H >= 1 && H <= 100000))
      fail(file, ": image size ", W, " x ", H, ", expected 1..100000 each");
    f.imageWidth = int(W);
    f.imageHeight = int(H);
    f.cropScale = s;
    f.cropCenter = Eigen::Vector2f(cx, cy);
    f.params.sampling = Sampling::Reference;
    if (o.keepMesh) {
      f.mesh = ((V.rowwise() + f.params.Th.transpose()) / o.scale).eval();
      f.meshFaces = F;
    }
    if (!f.input.pose45.allFinite() || !f.input.root.allFinite() || !f.params.Th.allFinite() ||
        !f.params.cam.K.allFinite() || !f.params.rayBox->first.allFinite() ||
        !f.params.rayBox->second.allFinite())
      fail(file, ": non-finite or out-of-range MANO, camera or joint values");
    out.push_back(f);
  }
  return out;
}
}  // namespace

}  // namespace hvr
