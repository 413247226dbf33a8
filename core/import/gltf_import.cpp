#include "core/import/gltf_import.h"

#include "core/formats/tinygltf.h"

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <algorithm>
#include <cstring>
#include <map>

#include "core/base/error.h"

namespace hvr {

namespace {

// WebXR joint name -> MANO joint (skin) and whether the joint position defines that MANO joint.
struct JointMap {
  const char* webxr;
  int manoBone;   // bone that receives this joint's skinning weight
  int manoJoint;  // MANO joint located at this WebXR joint (-1: none)
  int tip;        // tip slot (thumb, index, middle, ring, pinky) or -1
};
constexpr JointMap kJointMap[] = {
    {"wrist", 0, 0, -1},
    {"thumb-metacarpal", 13, 13, -1},
    {"thumb-phalanx-proximal", 14, 14, -1},
    {"thumb-phalanx-distal", 15, 15, -1},
    {"thumb-tip", 15, -1, 0},
    {"index-finger-metacarpal", 0, -1, -1},
    {"index-finger-phalanx-proximal", 1, 1, -1},
    {"index-finger-phalanx-intermediate", 2, 2, -1},
    {"index-finger-phalanx-distal", 3, 3, -1},
    {"index-finger-tip", 3, -1, 1},
    {"middle-finger-metacarpal", 0, -1, -1},
    {"middle-finger-phalanx-proximal", 4, 4, -1},
    {"middle-finger-phalanx-intermediate", 5, 5, -1},
    {"middle-finger-phalanx-distal", 6, 6, -1},
    {"middle-finger-tip", 6, -1, 2},
    {"ring-finger-metacarpal", 0, -1, -1},
    {"ring-finger-phalanx-proximal", 10, 10, -1},
    {"ring-finger-phalanx-intermediate", 11, 11, -1},
    {"ring-finger-phalanx-distal", 12, 12, -1},
    {"ring-finger-tip", 12, -1, 3},
    {"pinky-finger-metacarpal", 0, -1, -1},
    {"pinky-finger-phalanx-proximal", 7, 7, -1},
    {"pinky-finger-phalanx-intermediate", 8, 8, -1},
    {"pinky-finger-phalanx-distal", 9, 9, -1},
    {"pinky-finger-tip", 9, -1, 4},
};

Eigen::Matrix4d nodeLocal(const tinygltf::Node& n) {
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  if (n.matrix.size() == 16) {
    for (int c = 0; c < 4; ++c)
      for (int r = 0; r < 4; ++r) m(r, c) = n.matrix[size_t(c * 4 + r)];
    return m;
  }
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity(), R = Eigen::Matrix4d::Identity(),
                  S = Eigen::Matrix4d::Identity();
  if (n.translation.size() == 3)
    T.topRightCorner<3, 1>() << n.translation[0], n.translation[1], n.translation[2];
  if (n.rotation.size() == 4)
    R.topLeftCorner<3, 3>() =
        Eigen::Quaterniond(n.rotation[3], n.rotation[0], n.rotation[1], n.rotation[2])
            .toRotationMatrix();
  if (n.scale.size() == 3) S.diagonal().head<3>() << n.scale[0], n.scale[1], n.scale[2];
  return T * R * S;
}

// Reads accessor `idx` as doubles (any component type), `comps` values per element.
std::vector<double> readAccessor(const tinygltf::Model& m, int idx, int comps,
                                 const std::string& what) {
  if (idx < 0 || size_t(idx) >= m.accessors.size())
    fail(what, ": accessor ", idx, " does not exist");
  const auto& a = m.accessors[size_t(idx)];
  if (a.bufferView < 0 || size_t(a.bufferView) >= m.bufferViews.size())
    fail(what, ": accessor ", idx, " has no buffer view");
  const auto& bv = m.bufferViews[size_t(a.bufferView)];
  const auto& buf = m.buffers[size_t(bv.buffer)];
  const int csize = tinygltf::GetComponentSizeInBytes(uint32_t(a.componentType));
  const int ncomp = tinygltf::GetNumComponentsInType(uint32_t(a.type));
  if (ncomp != comps)
    fail(what, ": accessor ", idx, " has ", ncomp, " components, expected ", comps);
  const size_t stride = bv.byteStride ? bv.byteStride : size_t(csize * ncomp);
  const size_t base = bv.byteOffset + a.byteOffset;
  if (a.count > 0 && (base + stride * (a.count - 1) + size_t(csize * ncomp) > buf.data.size() ||
                      base + stride * (a.count - 1) + size_t(csize * ncomp) >
                          bv.byteOffset + bv.byteLength + a.byteOffset + stride))
    fail(what, ": accessor ", idx, " reads past its buffer");
  std::vector<double> out(a.count * size_t(comps));
  for (size_t i = 0; i < a.count; ++i)
    for (int c = 0; c < comps; ++c) {
      const uint8_t* p = buf.data.data() + base + stride * i + size_t(c * csize);
      double v = 0;
      switch (a.componentType) {
        case TINYGLTF_COMPONENT_TYPE_FLOAT: {
          float f;
          std::memcpy(&f, p, 4);
          v = f;
          break;
        }
        case TINYGLTF_COMPONENT_TYPE_UNSIGNED_BYTE: v = *p; break;
        case TINYGLTF_COMPONENT_TYPE_UNSIGNED_SHORT: {
          uint16_t s;
          std::memcpy(&s, p, 2);
          v = s;
          break;
        }
        case TINYGLTF_COMPONENT_TYPE_UNSIGNED_INT: {
          uint32_t s;
          std::memcpy(&s, p, 4);
          v = s;
          break;
        }
        default:
          fail(what, ": accessor ", idx, " has unsupported component type ", a.componentType);
      }
      out[i * size_t(comps) + size_t(c)] = v;
    }
  return out;
}

}  // namespace

MatXf syntheticShapeSpace(const MatX3f& vt, const MatXf& W, const MatX3f& J,
                          const std::array<int, 5>& tips) {
  const Eigen::Index V = vt.rows();
  constexpr int B = 10;
  MatXf sd = MatXf::Zero(3 * V, B);
  const Vec3f wrist = J.row(0);
  // Palm frame: forward = wrist -> middle1, lateral = index1 -> pinky1 (orthogonalised).
  Vec3f fwd = (Vec3f(J.row(4)) - wrist).normalized();
  Vec3f lat = Vec3f(J.row(7)) - Vec3f(J.row(1));
  lat = (lat - lat.dot(fwd) * fwd).normalized();
  const float palmLen = (Vec3f(J.row(4)) - wrist).norm();
  const Vec3f palmCentre = 0.5f * (wrist + Vec3f(J.row(4)));
  // Fingers: bones and their chain (proximal joint, tip vertex).
  const int chain[5][3] = {{13, 14, 15}, {1, 2, 3}, {4, 5, 6}, {10, 11, 12}, {7, 8, 9}};
  auto put = [&](Eigen::Index v, int b, const Vec3f& d) { sd.block<3, 1>(3 * v, b) = d; };
  for (Eigen::Index v = 0; v < V; ++v) {
    const Vec3f p = vt.row(v);
    put(v, 0, 0.1f * (p - wrist));                        // 0 overall size
    put(v, 1, 0.1f * ((p - palmCentre).dot(lat)) * lat);  // 1 palm width
    // 2 thickness: radial offset from the vertex's own bone segment.
    Eigen::Index k;
    W.row(v).maxCoeff(&k);
    Vec3f a = J.row(k), b;
    int child = -1;
    for (int c = 1; c < kNumJoints; ++c)
      if (kManoParents[c] == int(k) && (child < 0 || c == 4)) child = c;
    if (child >= 0)
      b = J.row(child);
    else {
      int f = 0;
      for (int i = 0; i < 5; ++i)
        if (chain[i][2] == int(k)) f = i;
      b = vt.row(tips[size_t(f)]);
    }
    if (k == 0) b = J.row(4);
    Vec3f ab = b - a;
    float s = std::clamp((p - a).dot(ab) / std::max(1e-12f, ab.squaredNorm()), 0.f, 1.f);
    put(v, 2, 0.1f * (p - (a + s * ab)));
    // 3..8 finger lengths (all, thumb, index, middle, ring, pinky): stretch along each finger from
    // its base.
    for (int f = 0; f < 5; ++f) {
      float wf = W(v, chain[f][0]) + W(v, chain[f][1]) + W(v, chain[f][2]);
      if (wf <= 0) continue;
      Vec3f base = J.row(chain[f][0]);
      Vec3f axis = (Vec3f(vt.row(tips[size_t(f)])) - base).normalized();
      Vec3f d = 0.1f * wf * std::max(0.f, (p - base).dot(axis)) * axis;
      sd.block<3, 1>(3 * v, 3) += d;
      put(v, 4 + f, d);
    }
    // 9 palm length: points beyond the wrist move with the palm end along the forward axis.
    float along = std::clamp((p - wrist).dot(fwd), 0.f, palmLen);
    put(v, 9, 0.1f * along * fwd);
  }
  return sd;
}

HandModel importGltfHand(const std::string& path, const GltfImportOptions& opt) {
  tinygltf::TinyGLTF loader;
  tinygltf::Model model;
  std::string err, warn;
  bool ok = path.size() > 4 && path.substr(path.size() - 4) == ".glb"
                ? loader.LoadBinaryFromFile(&model, &err, &warn, path)
                : loader.LoadASCIIFromFile(&model, &err, &warn, path);
  if (!ok) fail(path, ": cannot read glTF: ", err);
  // Global node transforms.
  std::vector<Eigen::Matrix4d> global(model.nodes.size(), Eigen::Matrix4d::Identity());
  std::vector<int> parent(model.nodes.size(), -1);
  for (size_t i = 0; i < model.nodes.size(); ++i)
    for (int c : model.nodes[i].children)
      if (c >= 0 && size_t(c) < model.nodes.size()) parent[size_t(c)] = int(i);
  std::function<Eigen::Matrix4d(int, int)> globalOf = [&](int n, int depth) -> Eigen::Matrix4d {
    if (depth > 64) fail(path, ": node hierarchy deeper than 64 (a cycle?)");
    Eigen::Matrix4d l = nodeLocal(model.nodes[size_t(n)]);
    return parent[size_t(n)] < 0 ? l : Eigen::Matrix4d(globalOf(parent[size_t(n)], depth + 1) * l);
  };
  for (size_t i = 0; i < model.nodes.size(); ++i) global[i] = globalOf(int(i), 0);
  int meshNode = -1;
  for (size_t i = 0; i < model.nodes.size(); ++i)
    if (model.nodes[i].mesh >= 0 && model.nodes[i].skin >= 0) meshNode = int(i);
  if (meshNode < 0) fail(path, ": no skinned mesh node");
  const auto& node = model.nodes[size_t(meshNode)];
  const auto& skin = model.skins[size_t(node.skin)];
  const auto& prim = model.meshes[size_t(node.mesh)].primitives.at(0);
  for (const char* a : {"POSITION", "JOINTS_0", "WEIGHTS_0"})
    if (!prim.attributes.count(a)) fail(path, ": skinned primitive has no ", a, " attribute");
  auto pos = readAccessor(model, prim.attributes.at("POSITION"), 3, path);
  auto jnt = readAccessor(model, prim.attributes.at("JOINTS_0"), 4, path);
  auto wgt = readAccessor(model, prim.attributes.at("WEIGHTS_0"), 4, path);
  auto idx = readAccessor(model, prim.indices, 1, path);
  const size_t n = pos.size() / 3;
  if (idx.size() % 3) fail(path, ": index count ", idx.size(), " is not a multiple of 3");
  // Skin joint -> MANO bone.
  std::vector<int> skinToBone(skin.joints.size(), -1);
  std::array<Vec3f, kNumJoints> jointPos;
  std::array<bool, kNumJoints> haveJoint{};
  std::array<Vec3f, 5> tipPos;
  for (size_t s = 0; s < skin.joints.size(); ++s) {
    const std::string& nm = model.nodes[size_t(skin.joints[s])].name;
    for (auto& jm : kJointMap)
      if (nm == jm.webxr || nm.find(jm.webxr) != std::string::npos) {
        if (std::strcmp(jm.webxr, "wrist") == 0 && nm != "wrist") continue;
        skinToBone[s] = jm.manoBone;
        Eigen::Vector4d p = global[size_t(skin.joints[s])].col(3);
        if (jm.manoJoint >= 0) {
          jointPos[size_t(jm.manoJoint)] = p.head<3>().cast<float>();
          haveJoint[size_t(jm.manoJoint)] = true;
        }
        if (jm.tip >= 0) tipPos[size_t(jm.tip)] = p.head<3>().cast<float>();
      }
    if (skinToBone[s] < 0) fail(path, ": skin joint '", nm, "' is not a WebXR hand joint");
  }
  for (int k = 0; k < kNumJoints; ++k)
    if (!haveJoint[size_t(k)]) fail(path, ": no WebXR joint for MANO joint '", kJointNames[k], "'");
  // Weld positions (UV seams split vertices).
  const Eigen::Matrix4d M = global[size_t(meshNode)];
  std::map<std::array<float, 3>, int> weld;
  std::vector<int> remap(n);
  std::vector<Vec3f> verts;
  std::vector<Eigen::Matrix<float, 16, 1>> wts;
  std::vector<int> wcount;
  for (size_t i = 0; i < n; ++i) {
    Eigen::Vector4d p = M * Eigen::Vector4d(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2], 1.0);
    std::array<float, 3> key = {float(p.x()), float(p.y()), float(p.z())};
    auto [it, inserted] = weld.emplace(key, int(verts.size()));
    if (inserted) {
      verts.emplace_back(key[0], key[1], key[2]);
      wts.push_back(Eigen::Matrix<float, 16, 1>::Zero());
      wcount.push_back(0);
    }
    remap[i] = it->second;
    Eigen::Matrix<float, 16, 1> w = Eigen::Matrix<float, 16, 1>::Zero();
    for (int c = 0; c < 4; ++c) {
      size_t j = size_t(jnt[4 * i + size_t(c)]);
      if (j >= skinToBone.size())
        fail(path, ": vertex ", i, " references skin joint ", j, " of ", skinToBone.size());
      w[skinToBone[j]] += float(wgt[4 * i + size_t(c)]);
    }
    wts[size_t(it->second)] += w;
    wcount[size_t(it->second)]++;
  }
  HandModel h;
  const Eigen::Index V = Eigen::Index(verts.size());
  h.v_template.resize(V, 3);
  h.weights.resize(V, kNumJoints);
  for (Eigen::Index v = 0; v < V; ++v) {
    h.v_template.row(v) = verts[size_t(v)].transpose();
    Eigen::Matrix<float, 16, 1> w = wts[size_t(v)] / float(wcount[size_t(v)]);
    float s = w.sum();
    if (!(s > 0)) fail(path, ": welded vertex ", v, " has zero skinning weight");
    h.weights.row(v) = (w / s).transpose();
  }
  h.faces.resize(Eigen::Index(idx.size() / 3), 3);
  for (size_t i = 0; i < idx.size(); ++i) {
    if (idx[i] >= double(n)) fail(path, ": index ", i, " is ", idx[i], ", expected < ", n);
    h.faces.data()[i] = remap[size_t(idx[i])];
  }
  // Drop faces degenerated by welding.
  {
    MatX3i f2(h.faces.rows(), 3);
    Eigen::Index m = 0;
    for (Eigen::Index f = 0; f < h.faces.rows(); ++f)
      if (h.faces(f, 0) != h.faces(f, 1) && h.faces(f, 1) != h.faces(f, 2) &&
          h.faces(f, 0) != h.faces(f, 2))
        f2.row(m++) = h.faces.row(f);
    h.faces = f2.topRows(m);
  }
  // Tip vertices: nearest vertex to each WebXR tip joint.
  for (int t = 0; t < 5; ++t) {
    Eigen::Index best;
    (h.v_template.rowwise() - tipPos[size_t(t)].transpose())
        .rowwise()
        .squaredNorm()
        .minCoeff(&best);
    h.tip_ids[size_t(t)] = int(best);
  }
  // Joint regressor: for each joint, the K nearest vertices with weights closest to uniform that
  // reproduce the joint exactly (min ||w - 1/K||^2 s.t. sum w = 1, sum w v = J).
  const int K = std::min<int>(opt.regressorNeighbours, int(V));
  h.J_regressor = MatXf::Zero(kNumJoints, V);
  for (int k = 0; k < kNumJoints; ++k) {
    std::vector<std::pair<float, int>> d(static_cast<size_t>(V));
    for (Eigen::Index v = 0; v < V; ++v)
      d[size_t(v)] = {(Vec3f(h.v_template.row(v)) - jointPos[size_t(k)]).squaredNorm(), int(v)};
    std::partial_sort(d.begin(), d.begin() + K, d.end());
    Eigen::MatrixXd A(4, K);
    for (int i = 0; i < K; ++i) {
      A.block<3, 1>(0, i) = h.v_template.row(d[size_t(i)].second).transpose().cast<double>();
      A(3, i) = 1.0;
    }
    Eigen::VectorXd w0 = Eigen::VectorXd::Constant(K, 1.0 / K);
    Eigen::Vector4d b;
    b << jointPos[size_t(k)].cast<double>(), 1.0;
    Eigen::VectorXd w = w0 + A.transpose() * (A * A.transpose()).ldlt().solve(b - A * w0);
    for (int i = 0; i < K; ++i) h.J_regressor(k, d[size_t(i)].second) = float(w[i]);
  }
  MatX3f J = h.J_regressor * h.v_template;
  h.shapedirs = syntheticShapeSpace(h.v_template, h.weights, J, h.tip_ids);
  h.posedirs = MatXf::Zero(3 * V, kNumPoseFeatures);
  h.hands_mean = Eigen::VectorXf::Zero(45);
  h.hands_components = MatXf::Identity(45, 45);
  h.parents = kManoParents;
  // Side from the thumb: for a right hand, (index1 - wrist) x (pinky1 - wrist) points to the palm
  // side opposite of a left hand; use the file name as the authority when it says so.
  h.side = path.find("left") != std::string::npos ? Side::Left : Side::Right;
  h.name = opt.name.empty() ? std::string("gltf-") + sideName(h.side) : opt.name;
  h.license = opt.license;
  h.seal_loop = findBoundaryLoop(h.faces, int(V));
  h.validate();
  return h;
}

}  // namespace hvr
