#include "core/hand/pose.h"

#include <cmath>
#include <nlohmann/json.hpp>

#include "core/base/error.h"
#include "core/base/json.h"
#include "core/geometry/camera.h"

namespace hvr {

namespace {
void checkFiniteVec(const std::vector<float>& v, const char* field, const std::string& what) {
  for (size_t i = 0; i < v.size(); ++i)
    if (!std::isfinite(v[i]))
      fail(what, ": field '", field, "'[", i, "] is ", v[i], ", expected a finite number");
}
// Numbers as smplx's MANO layer writes them too: a batch of one ([[...]]) is that pose, and
// hand_pose may be (15, 3) rows; a batch of more poses is an error (one pose per request; a poses
// file holds several). rowsOf3: the field may come as that many rows of 3 (hand_pose: 15).
std::vector<float> readFloats(const nlohmann::json& jin, const char* field, const std::string& what,
                              size_t rowsOf3 = 0) {
  if (!jin.is_array()) fail(what, ": field '", field, "' must be an array of numbers");
  const nlohmann::json* j = &jin;
  if (j->size() == 1 && (*j)[0].is_array()) j = &(*j)[0];  // a batch of one
  const bool rows = !j->empty() && (*j)[0].is_array();
  if (rows && rowsOf3 == 0)
    fail(what, ": field '", field, "' holds ", j->size(), " rows: a batch of ", j->size(),
         " poses; hvr takes one pose per request");
  std::vector<float> out;
  // element [i] (k < 0) or [i][k]
  auto number = [&](const nlohmann::json& v, size_t i, int k) {
    if (!v.is_number()) {
      const std::string shown = v.dump().substr(0, 40);
      if (k < 0) fail(what, ": field '", field, "'[", i, "] is ", shown, ", expected a number");
      fail(what, ": field '", field, "'[", i, "][", k, "] is ", shown, ", expected a number");
    }
    out.push_back(v.get<float>());
  };
  for (size_t i = 0; i < j->size(); ++i) {
    const nlohmann::json& e = (*j)[i];
    if (!rows) {
      number(e, i, -1);
      continue;
    }
    if (!e.is_array() || e.size() != 3 || j->size() != rowsOf3)
      fail(what, ": field '", field, "' has ", j->size(), " rows",
           e.is_array() ? " of " + std::to_string(e.size()) : std::string(), ", expected ",
           3 * rowsOf3, " numbers or ", rowsOf3,
           " rows of 3 (a batch of more than one pose is not taken: one pose per request)");
    for (int k = 0; k < 3; ++k) number(e[k], i, k);
  }
  return out;
}
Vec3f readVec3(const nlohmann::json& j, const char* field, const std::string& what) {
  auto v = readFloats(j, field, what);
  if (v.size() != 3) fail(what, ": field '", field, "' has length ", v.size(), ", expected 3");
  return Vec3f(v[0], v[1], v[2]);
}
}  // namespace

void HandPose::validate(const std::string& what) const {
  if (pca.empty() && hand.size() != 45)
    fail(what, ": field 'hand_pose' has length ", hand.size(), ", expected 45");
  if (!pca.empty() && !hand.empty())
    fail(what, ": give either 'hand_pose' (45) or 'pca', not both");
  if (pca.size() > 45) fail(what, ": field 'pca' has length ", pca.size(), ", expected at most 45");
  checkFiniteVec(hand, "hand_pose", what);
  checkFiniteVec(pca, "pca", what);
  checkFiniteVec(betas, "betas", what);
  for (int i = 0; i < 3; ++i) {
    if (!std::isfinite(global_orient[i]))
      fail(what, ": field 'global_orient'[", i, "] is ", global_orient[i],
           ", expected a finite number");
    if (!std::isfinite(transl[i]))
      fail(what, ": field 'transl'[", i, "] is ", transl[i], ", expected a finite number");
    if (std::abs(transl[i]) > kMaxTranslationM)
      fail(what, ": field 'transl'[", i, "] is ", transl[i],
           " m, expected |transl| <= ", kMaxTranslationM, " m");
  }
}

Eigen::Matrix<float, 16, 3, Eigen::RowMajor> HandPose::fullPose(const HandModel& m) const {
  validate();
  Eigen::Matrix<float, 45, 1> h;
  if (!pca.empty()) {
    h.setZero();
    for (size_t i = 0; i < pca.size(); ++i)
      h += pca[i] * m.hands_components.row(Eigen::Index(i)).transpose();
  } else {
    for (int i = 0; i < 45; ++i) h[i] = hand[size_t(i)];
  }
  if (convention == PoseConvention::MeanRelative) h += m.hands_mean;
  Eigen::Matrix<float, 16, 3, Eigen::RowMajor> P;
  P.row(0) = global_orient.transpose();
  for (int j = 0; j < 15; ++j) P.row(j + 1) << h[3 * j], h[3 * j + 1], h[3 * j + 2];
  return P;
}

Eigen::VectorXf HandPose::betaVector(const HandModel& m) const {
  if (int(betas.size()) > m.numBetas())
    fail("pose: field 'betas' has length ", betas.size(), ", the hand model has ", m.numBetas(),
         " shape components");
  Eigen::VectorXf b = Eigen::VectorXf::Zero(m.numBetas());
  for (size_t i = 0; i < betas.size(); ++i) b[Eigen::Index(i)] = betas[i];
  return b;
}

HandPose HandPose::fromJson(const std::string& text, const std::string& what) {
  const nlohmann::json j = parseJsonObject(text, what);
  HandPose p;
  for (auto& [k, v] : j.items()) {
    if (k == "hand_pose")
      p.hand = readFloats(v, "hand_pose", what, 15);
    else if (k == "pca")
      p.pca = readFloats(v, "pca", what);
    else if (k == "global_orient")
      p.global_orient = readVec3(v, "global_orient", what);
    else if (k == "transl")
      p.transl = readVec3(v, "transl", what);
    else if (k == "betas")
      p.betas = readFloats(v, "betas", what);
    else if (k == "convention") {
      std::string c = v.is_string() ? v.get<std::string>() : v.dump();
      if (c == "flat")
        p.convention = PoseConvention::FlatRelative;
      else if (c == "mean")
        p.convention = PoseConvention::MeanRelative;
      else
        fail(what, ": field 'convention' is ", v.dump(), ", expected \"flat\" or \"mean\"");
    } else if (k ==
               "flat_hand_mean") {  // smplx's switch: true = hand_pose relative to the flat hand
      if (!v.is_boolean())
        fail(what, ": field 'flat_hand_mean' is ", v.dump().substr(0, 40),
             ", expected true or false");
      // (the keys come in order: "convention", when given, has been read)
      const PoseConvention c =
          v.get<bool>() ? PoseConvention::FlatRelative : PoseConvention::MeanRelative;
      if (j.contains("convention") && c != p.convention)
        fail(what, ": field 'flat_hand_mean' is ", v.dump(), " but 'convention' is ",
             j.at("convention").dump(), "; give one of them");
      p.convention = c;
    } else if (k == "side") {
      const std::string c = v.is_string() ? v.get<std::string>() : v.dump();
      if (c == "right")
        p.side = Side::Right;
      else if (c == "left")
        p.side = Side::Left;
      else
        fail(what, ": field 'side' is ", v.dump().substr(0, 40),
             ", expected \"right\" or \"left\"");
    } else if (k == "transl_origin") {
      if (!v.is_string() || !parseTranslOrigin(v.get<std::string>(), &p.translOrigin))
        fail(what, ": field 'transl_origin' is ", v.dump().substr(0, 40),
             ", expected \"mano\" (smplx: transl moves the MANO layer's output) or "
             "\"middle_mcp\" (transl is where the posed middle-finger MCP joint goes)");
    } else if (k == "comment" || k == "name") {
    } else {
      fail(what, ": unknown field '", k,
           "' (expected hand_pose, pca, convention or flat_hand_mean, global_orient, transl, "
           "transl_origin, betas, side; comment and name are free text)");
    }
  }
  if (p.hand.empty() && p.pca.empty()) p.hand.assign(45, 0.f);
  p.validate(what);
  return p;
}

void HandPose::checkForAvatar(const std::string& what) const {
  if (!pca.empty()) fail(what, ": avatars take 45 axis-angles ('hand_pose'), not PCA coefficients");
  if (convention == PoseConvention::MeanRelative)
    fail(what,
         ": the pose is relative to hands_mean (\"convention\": \"mean\" or \"flat_hand_mean\": "
         "false), but a neural avatar "
         "stores no hands_mean; send flat-hand relative poses (hand_pose + your MANO model's "
         "hands_mean, with \"convention\": \"flat\")");
  for (size_t i = 0; i < betas.size(); ++i)
    if (betas[i] != 0.f)
      fail(what, ": field 'betas'[", i, "] is ", betas[i],
           ", but a neural avatar's shape is its own (fitted by M_shape; the original "
           "code ignores betas too): betas shape the mesh preview (--mode mesh) only; drop them or "
           "set them to 0");
}

HandPose HandPose::load(const std::string& path) {
  return fromJson(readTextFile(path, "pose file"), path);
}

const char* translOriginName(TranslOrigin o) {
  return o == TranslOrigin::MiddleMcp ? "middle_mcp" : "mano";
}

bool parseTranslOrigin(const std::string& s, TranslOrigin* out) {
  if (s.empty() || s == "mano")
    *out = TranslOrigin::Mano;
  else if (s == "middle_mcp")
    *out = TranslOrigin::MiddleMcp;
  else
    return false;
  return true;
}

MatX3f posedHandMesh(const HandModel& m, const HandPose& p, MatX3i* faces, bool* mirrored) {
  const bool mirror = p.side != m.side;
  // The mirrored pose in the model's own terms: its hands_mean and PCA basis are the other hand's
  // mirrored, so axis-angles are mirrored and PCA coefficients stay.
  HandPose q = p;
  if (mirror) {
    for (size_t i = 0; i < q.hand.size(); ++i)
      if (i % 3 != 0) q.hand[i] = -q.hand[i];
    q.global_orient = Vec3f(p.global_orient.x(), -p.global_orient.y(), -p.global_orient.z());
    q.transl.x() = -p.transl.x();
    q.side = m.side;
  }
  HandOutput o = forwardHand(m, q.fullPose(m), q.betaVector(m), q.transl);
  if (q.translOrigin == TranslOrigin::MiddleMcp) {  // the posed middle MCP (joint 4) at transl
    const Vec3f j4 = o.transforms[4].topRightCorner<3, 1>();
    o.vertices.rowwise() -= (j4 - q.transl).transpose();
  }
  MatX3f V = std::move(o.vertices);
  *faces = m.faces;
  sealMesh(m.seal_loop, &V, faces);
  if (mirror) {
    V.col(0) *= -1.f;
    faces->col(1).swap(faces->col(2));
  }
  if (mirrored) *mirrored = mirror;
  return V;
}

}  // namespace hvr
