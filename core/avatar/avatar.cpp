// Loading an avatar file: the metadata defaults, the weight-norm fold, every network's tensors
// checked by name and shape (Loader), the pose-independent caches built at load, the calibrated
// shell. Why one file of ~460 lines: Avatar::fromTensorFile is one checked walk over the file's
// tensors.
#include "core/avatar/avatar.h"

#include <tbb/parallel_for.h>

#include <cmath>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <string_view>

#include "core/base/error.h"
#include "core/formats/safetensors.h"
#include "core/formats/torch_checkpoint.h"
#include "core/formats/zip_reader.h"

namespace hvr {

using kern::Dense;
using kern::RowMat;

void foldWeightNorm(TensorFile* f) {
  std::vector<std::string> layers;
  for (auto& [k, t] : f->tensors)
    if (k.size() > 9 && k.substr(k.size() - 9) == ".weight_g")
      layers.push_back(k.substr(0, k.size() - 9));
  for (auto& l : layers) {
    const Tensor& g = f->get(l + ".weight_g", {-1, 1}, "avatar");
    const Tensor& v = f->get(l + ".weight_v", {g.shape[0], -1}, "avatar");
    const int64_t out = v.shape[0], in = v.shape[1];
    auto gv = g.toFloat(), vv = v.toFloat();
    std::vector<float> w(static_cast<size_t>(out * in));
    for (int64_t o = 0; o < out; ++o) {
      double n = 0;
      for (int64_t i = 0; i < in; ++i) n += double(vv[size_t(o * in + i)]) * vv[size_t(o * in + i)];
      const float s = float(gv[size_t(o)] / std::sqrt(n));
      for (int64_t i = 0; i < in; ++i) w[size_t(o * in + i)] = vv[size_t(o * in + i)] * s;
    }
    f->tensors[l + ".weight"] = Tensor::fromFloat({out, in}, w.data());
    f->tensors.erase(l + ".weight_g");
    f->tensors.erase(l + ".weight_v");
  }
}

void fillDefaultAvatarMetadata(TensorFile* f) {
  const std::map<std::string, std::string> defs = {{"format", "hvr.avatar/1"},
                                                   {"name", "avatar"},
                                                   {"side", "right"},
                                                   {"sigma", "0.05"},
                                                   {"soft_beta", "0.05"},
                                                   {"bbox_padding", "2.0"},
                                                   {"scale", "10.0"},
                                                   {"pose_offset", "0.01"},
                                                   {"center_joint", "4"},
                                                   {"knn", "4"},
                                                   {"n_tight", "128"},
                                                   {"n_extended", "128"},
                                                   {"n_ray_samples", "64"},
                                                   {"ray_box_offset", "0.01"},
                                                   {"ray_box_test_pad", "0.01"},
                                                   {"distal_ids", "[333,444,672,555,744]"},
                                                   {"flat_hand_mean", "true"},
                                                   {"config", "test_cap0"}};
  for (auto& [k, v] : defs)
    if (!f->metadata.count(k)) f->metadata[k] = v;
}

namespace {

struct Loader {
  const TensorFile& f;
  std::string what;

  const Tensor& get(const std::string& key, const std::vector<int64_t>& shape) const {
    return f.get(key, shape, what);
  }
  std::vector<float> floats(const std::string& key, const std::vector<int64_t>& shape) const {
    const Tensor& t = get(key, shape);
    auto v = t.toFloat();
    for (size_t i = 0; i < v.size(); ++i)
      if (!std::isfinite(v[i]))
        fail(what, ": tensor '", key, "' has a non-finite value at flat index ", i);
    return v;
  }
  Dense linear(const std::string& key, int64_t out, int64_t in, bool bias = true) const {
    const Tensor& w = get(key + ".weight", {out, in});
    auto wv = floats(key + ".weight", {out, in});
    std::vector<float> bv;
    if (bias) bv = floats(key + ".bias", {w.shape[0]});
    return Dense::fromTorch(wv.data(), int(w.shape[0]), int(w.shape[1]),
                            bias ? bv.data() : nullptr);
  }
  kern::PointNet pointnet(const std::string& p, int64_t in) const {
    kern::PointNet n;
    n.fcPos = linear(p + ".fc_pos", -1, in);
    const int64_t h2 = n.fcPos.out(), h = h2 / 2;
    if (h2 % 2)
      fail(what, ": tensor '", p, ".fc_pos.weight' has ", h2, " outputs, expected an even width");
    const char* names[4] = {"block_0", "block_1", "block_3", "block_4"};
    for (int b = 0; b < 4; ++b) {
      const std::string k = p + "." + names[b];
      n.blk[size_t(b)].fc0 = linear(k + ".fc_0", h, h2);
      n.blk[size_t(b)].fc1 = linear(k + ".fc_1", h, h);
      n.blk[size_t(b)].shortcut = linear(k + ".shortcut", h, h2, false);
    }
    n.fcC = linear(p + ".fc_c", -1, h);
    return n;
  }
  std::vector<int64_t> ints(const std::string& key, const std::vector<int64_t>& shape) const {
    return get(key, shape).toInt64();
  }
};

float metaFloat(const TensorFile& f, const std::string& k, const std::string& what) {
  std::string v = f.meta(k);
  try {
    size_t n;
    float x = std::stof(v, &n);
    if (n != v.size() || !std::isfinite(x)) throw 1;
    return x;
  } catch (...) {
    fail(what, ": metadata '", k, "' is '", v, "', expected a finite number");
  }
}
int metaInt(const TensorFile& f, const std::string& k, const std::string& what, int lo, int hi) {
  std::string v = f.meta(k);
  try {
    size_t n;
    long x = std::stol(v, &n);
    if (n != v.size() || x < lo || x > hi) throw 1;
    return int(x);
  } catch (...) {
    fail(what, ": metadata '", k, "' is '", v, "', expected an integer in [", lo, ", ", hi, "]");
  }
}
std::vector<int> metaIntList(const TensorFile& f, const std::string& k, const std::string& what) {
  std::string v = f.meta(k);
  if (v.empty()) return {};
  try {
    auto j = nlohmann::json::parse(v);
    return j.get<std::vector<int>>();
  } catch (...) {
    fail(what, ": metadata '", k, "' is not a JSON list of integers");
  }
}

}  // namespace

Avatar Avatar::fromTensorFile(TensorFile f, const std::string& what) {
  foldWeightNorm(&f);
  fillDefaultAvatarMetadata(&f);
  Avatar a;
  Loader L{f, what};
  AvatarConfig& c = a.cfg;
  c.name = f.meta("name");
  std::string side = f.meta("side");
  if (side != "right" && side != "left")
    fail(what, ": metadata 'side' is '", side, "', expected 'right' or 'left'");
  c.side = side == "right" ? Side::Right : Side::Left;
  c.sigma = metaFloat(f, "sigma", what);
  c.softBeta = metaFloat(f, "soft_beta", what);
  c.bboxPadding = metaFloat(f, "bbox_padding", what);
  c.scale = metaFloat(f, "scale", what);
  c.poseOffset = metaFloat(f, "pose_offset", what);
  c.rayBoxOffset = metaFloat(f, "ray_box_offset", what);
  c.rayBoxTestPad = metaFloat(f, "ray_box_test_pad", what);
  c.centerJoint = metaInt(f, "center_joint", what, 0, 15);
  c.knn = metaInt(f, "knn", what, 4, 4);
  c.nTight = metaInt(f, "n_tight", what, 1, 1 << 16);
  c.nExtended = metaInt(f, "n_extended", what, 0, 1 << 16);
  c.nRaySamples = metaInt(f, "n_ray_samples", what, 2, 4096);
  if (!(c.sigma > 0) || !(c.scale > 0) || !(c.bboxPadding > 0))
    fail(what, ": metadata sigma, scale and bbox_padding must be > 0");

  // MANO-HD.
  const Tensor& vt = L.get("smpl_body.v_template", {-1, 3});
  const int64_t V = vt.shape[0];
  HandModel& h = a.hd;
  {
    auto v = L.floats("smpl_body.v_template", {V, 3});
    h.v_template = Eigen::Map<MatX3f>(v.data(), V, 3);
    h.faces = tensorToFaces(L.get("smpl_body.faces_tensor", {-1, 3}), V,
                            what + ": tensor 'smpl_body.faces_tensor'");
    auto w = L.floats("smpl_body.lbs_weights", {V, 16});
    h.weights = Eigen::Map<MatXf>(w.data(), V, 16);
    auto jr = L.floats("smpl_body.J_regressor", {16, V});
    h.J_regressor = Eigen::Map<MatXf>(jr.data(), 16, V);
    if (f.has("smpl_body.posedirs")) {
      auto pd = L.floats("smpl_body.posedirs", {135, 3 * V});
      h.posedirs = Eigen::Map<MatXf>(pd.data(), 135, 3 * V).transpose();
    } else {
      h.posedirs = MatXf::Zero(
          3 * V, 135);  // absent = no pose blend shapes (compact avatars, docs/formats.md)
    }
    auto par = L.ints("smpl_body.parents", {16});
    for (int k = 0; k < 16; ++k) h.parents[size_t(k)] = int(par[size_t(k)]);
    h.shapedirs = MatXf::Zero(3 * V, 0);
    h.hands_mean = Eigen::VectorXf::Zero(45);
    h.hands_components = MatXf::Identity(45, 45);
    auto d = metaIntList(f, "distal_ids", what);
    if (d.size() != 5) fail(what, ": metadata 'distal_ids' has ", d.size(), " entries, expected 5");
    for (int t = 0; t < 5; ++t) c.distal[size_t(t)] = d[size_t(t)];
    // tip_ids order thumb, index, middle, ring, pinky from distal (index, middle, pinky, ring,
    // thumb).
    h.tip_ids = {c.distal[4], c.distal[0], c.distal[1], c.distal[3], c.distal[2]};
    h.side = c.side;
    h.name = c.name;
    c.sealLoop = metaIntList(f, "seal_loop", what);
    if (c.sealLoop.empty()) c.sealLoop = findBoundaryLoop(h.faces, int(V));
    h.seal_loop = c.sealLoop;
    a.shellRegion.assign(size_t(V + 1), 16);
    for (int64_t v = 0; v < V; ++v) {
      Eigen::Index k;
      h.weights.row(v).maxCoeff(&k);
      a.shellRegion[size_t(v)] = uint8_t(k);
    }
    for (int v : c.sealLoop)
      if (v >= 0 && v < V) a.shellRegion[size_t(v)] = 16;
    if (f.metadata.count("shell_margins")) {
      ShellMargins& m = c.shell;
      nlohmann::json j;
      try {
        j = nlohmann::json::parse(f.meta("shell_margins"));
      } catch (const std::exception& e) {
        fail(what, ": metadata 'shell_margins' is not valid JSON: ", e.what());
      }
      m.perVertex = L.floats("hvr.shell_outside_dm", {V + 1});
      for (size_t v = 0; v < m.perVertex.size(); ++v)
        if (!(m.perVertex[v] >= 0 && m.perVertex[v] <= 10))
          fail(what, ": tensor 'hvr.shell_outside_dm' [", v, "] is ", m.perVertex[v],
               ", expected a distance in [0, 10] dm");
      m.outside = shellRegionMaxima(m.perVertex, a.shellRegion);
      if (j.is_object()) {
        if (j.contains("inside_dm") && j["inside_dm"].is_number())
          m.inside = j["inside_dm"].get<float>();
        if (j.contains("opaque_fraction") && j["opaque_fraction"].is_number())
          m.opaqueFraction = j["opaque_fraction"].get<float>();
        if (j.contains("how") && j["how"].is_string()) m.how = j["how"].get<std::string>();
        if (j.contains("interp_stride")) {
          const auto& v = j["interp_stride"];
          if (!v.is_number_integer() || v.get<int64_t>() < 1 || v.get<int64_t>() > 8)
            fail(what, ": metadata 'shell_margins.interp_stride' is ", v.dump().substr(0, 40),
                 ", expected an integer in [1, 8]");
          m.interpStride = v.get<int>();
        }
        // An optional number in [0, hi]; absent keeps the default (off).
        auto number = [&](const char* key, double hi, const char* note, float* out) {
          if (!j.contains(key)) return;
          const auto& v = j[key];
          if (!v.is_number() || !(v.get<double>() >= 0 && v.get<double>() <= hi))
            fail(what, ": metadata 'shell_margins.", key, "' is ", v.dump().substr(0, 40),
                 ", expected a number in [0, ", hi, "]", note);
          *out = v.get<float>();
        };
        number("pixel_tolerance", 1, "", &m.pixelTolerance);
        number("bone_margin_dm", 10, " (0 = off)", &m.boneMargin);
        if (j.contains("fast_bf16")) {
          const auto& v = j["fast_bf16"];
          if (!v.is_boolean())
            fail(what, ": metadata 'shell_margins.fast_bf16' is ", v.dump().substr(0, 40),
                 ", expected true or false");
          m.fastBf16 = v.get<bool>() ? 1 : 0;
        }
      }
      m.valid = true;
    }
    try {
      h.validate();
    } catch (const Error& e) {
      fail(what, ": the MANO-HD part is invalid: ", e.what());
    }
    if (f.has("smpl_body.transl")) {
      auto t = L.floats("smpl_body.transl", {1, 3});
      a.transl = Vec3f(t[0], t[1], t[2]);
    }
  }
  // Deformer M_shape.
  {
    if (f.has("deformer.vert_dict")) {
      const Tensor& vd = L.get("deformer.vert_dict", {1, V, -1});
      const int64_t pe = vd.shape[2];
      auto v = L.floats("deformer.vert_dict", {1, V, pe});
      a.vertDict = Eigen::Map<RowMat>(v.data(), V, pe);
    } else {  // absent = NeRF PE with 6 frequencies of the template (what the reference stores),
              // computed here
      a.vertDict.resize(V, 39);
      for (int64_t v = 0; v < V; ++v)
        for (int c = 0; c < 3; ++c) {
          const float x = h.v_template(v, c);
          a.vertDict(v, c) = x;
          for (int l = 0; l < 6; ++l) {
            const float fx = float(1 << l) * x;
            a.vertDict(v, 3 + 6 * l + c) = std::sin(fx);
            a.vertDict(v, 3 + 6 * l + 3 + c) = std::cos(fx);
          }
        }
    }
    const int64_t pe = a.vertDict.cols();
    a.deformer[0] = L.linear("deformer.lin0", -1, pe + 45);
    for (int l = 1; l < 4; ++l)
      a.deformer[size_t(l)] =
          L.linear("deformer.lin" + std::to_string(l), -1, a.deformer[size_t(l - 1)].out());
    a.deformer[4] = L.linear("deformer.lin4", 3, a.deformer[3].out());
    const int B = Avatar::kDeformBlock, nv = int(V);
    a.deformBase.resize(nv, a.deformer[0].out());
    tbb::parallel_for(0, (nv + B - 1) / B, [&](int blk) {
      const int v0 = blk * B, n = std::min(B, nv - v0);
      a.deformBase.middleRows(v0, n).noalias() =
          a.vertDict.middleRows(v0, n) * a.deformer[0].Wt.topRows(pe);
    });
  }
  // Partitioner and anchors.
  {
    const Tensor& tf = L.get("smpl_body.coap.partitioner.tight_face_tensor", {16, -1, 3});
    const Tensor& ef = L.get("smpl_body.coap.partitioner.extended_face_tensor", {16, -1, 3});
    const Tensor& tv = L.get("smpl_body.coap.partitioner.tight_vert_selector", {16, -1});
    auto facesOf = [&](const Tensor& t, const char* key,
                       std::array<std::vector<std::array<int32_t, 3>>, 16>& out) {
      auto v = t.toInt64();
      const int64_t n = t.shape[1];
      for (int k = 0; k < 16; ++k) {
        for (int64_t r = 0; r < n; ++r) {
          const int64_t* p = &v[size_t((k * n + r) * 3)];
          if (p[0] < 0 || p[1] < 0 || p[2] < 0) continue;  // -1 padding rows
          if (p[0] >= V || p[1] >= V || p[2] >= V)
            fail(what, ": tensor '", key, "' part ", k, " row ", r, " has a vertex id >= ", V);
          out[size_t(k)].push_back({int32_t(p[0]), int32_t(p[1]), int32_t(p[2])});
        }
        if (out[size_t(k)].empty()) fail(what, ": tensor '", key, "' has no faces for part ", k);
      }
    };
    facesOf(tf, "smpl_body.coap.partitioner.tight_face_tensor", a.tightFaces);
    facesOf(ef, "smpl_body.coap.partitioner.extended_face_tensor", a.extendedFaces);
    auto sel = tv.toInt64();
    const int64_t n = tv.shape[1];
    for (int k = 0; k < 16; ++k)
      for (int64_t r = 0; r < n; ++r) {
        int64_t id = sel[size_t(k * n + r)];
        if (id < 0 || id >= V)
          fail(what, ": tensor 'smpl_body.coap.partitioner.tight_vert_selector' part ", k,
               " has vertex id ", id);
        a.tightVerts[size_t(k)].push_back(int32_t(id));
      }
    const Tensor& sf = L.get("smpl_body.coap.partitioner.sample_face_tensor", {-1, 3});
    const int64_t A = sf.shape[0];
    auto sfi = sf.toInt64();
    auto w0 = L.floats("smpl_body.coap.partitioner.w0", {1, A});
    auto w1 = L.floats("smpl_body.coap.partitioner.w1", {1, A});
    auto w2 = L.floats("smpl_body.coap.partitioner.w2", {1, A});
    for (int64_t i = 0; i < A; ++i) {
      std::array<int32_t, 3> fa;
      for (int j = 0; j < 3; ++j) {
        int64_t id = sfi[size_t(i * 3 + j)];
        if (id < 0 || id >= V)
          fail(what, ": tensor 'smpl_body.coap.partitioner.sample_face_tensor' row ", i,
               " has vertex id ", id);
        fa[size_t(j)] = int32_t(id);
      }
      a.anchorFaces.push_back(fa);
      a.anchorBary.push_back({w0[size_t(i)], w1[size_t(i)], w2[size_t(i)]});
    }
    // PairOF networks.
    auto conn = L.ints("smpl_body.coap.connect", {30});
    for (int p = 0; p < 15; ++p) {
      for (int s = 0; s < 2; ++s) {
        int64_t b = conn[size_t(2 * p + s)];
        if (b < 0 || b > 15)
          fail(what, ": tensor 'smpl_body.coap.connect' entry ", 2 * p + s, " is ", b,
               ", expected a bone in [0, 15]");
        a.pairof.pairs[size_t(p)][size_t(s)] = int(b);
      }
    }
    a.pairof.part = L.pointnet("smpl_body.coap.part_encoder", 6);
    const int64_t lat = a.pairof.part.fcC.out();
    a.pairof.local = L.pointnet("smpl_body.coap.local_encoder", lat + 3);
    const int64_t feat = a.pairof.local.fcC.out();
    auto& d = a.pairof.dec;
    d[0] = L.linear("smpl_body.coap.decoder.lin0", -1, feat);
    d[1] = L.linear("smpl_body.coap.decoder.lin1", -1, d[0].out());
    d[2] = L.linear("smpl_body.coap.decoder.lin2", -1, d[1].out() + feat);
    d[3] = L.linear("smpl_body.coap.decoder.lin3", -1, d[2].out());
    d[4] = L.linear("smpl_body.coap.decoder.lin4", 1, d[3].out());
    a.pairof.sigma = c.sigma;
    a.pairof.softBeta = c.softBeta;
    a.pairof.bboxPadding = c.bboxPadding;
    // SELF.
    auto cd = L.floats("color_dict", {A, -1});
    const int64_t F = L.get("color_dict", {A, -1}).shape[1];
    a.self.colorDict = Eigen::Map<RowMat>(cd.data(), A, F);
    const int64_t P = L.get("anchor_embed", {A, -1}).shape[1];
    auto ae = L.floats("anchor_embed", {A, P});
    a.self.anchorEmbed = Eigen::Map<RowMat>(ae.data(), A, P);
    auto& cn = a.self.color;
    cn[0] = L.linear("color_network.lin0", -1, F);
    for (int l = 1; l < 4; ++l)
      cn[size_t(l)] =
          L.linear("color_network.lin" + std::to_string(l), -1, cn[size_t(l - 1)].out());
    cn[4] = L.linear("color_network.lin4", 3, cn[3].out());
    auto& sn = a.self.shadow;
    const int64_t din = 16 + P + 48;
    sn[0] = L.linear("shadow_network.lin0", -1, din);
    sn[1] = L.linear("shadow_network.lin1", -1, sn[0].out());
    sn[2] = L.linear("shadow_network.lin2", -1, sn[1].out() + din);
    sn[3] = L.linear("shadow_network.lin3", -1, sn[2].out());
    sn[4] = L.linear("shadow_network.lin4", 1, sn[3].out());
  }
  a.source = std::move(f);
  return a;
}

Avatar Avatar::load(const std::string& path) {
  auto bytes = readFileBytes(path, size_t(16) << 30);
  if (looksLikeZip(bytes.data(), bytes.size()) || (bytes.size() > 1 && bytes[0] == 0x80)) {
    PyRef root = loadTorchCheckpointBytes(std::move(bytes), path);
    PyRef net = root->kind == PyObj::Dict && root->get("network") ? root->get("network") : root;
    TensorFile f = stateDictToTensorFile(net, path);
    f.metadata["source"] = "reference checkpoint " + path;
    return fromTensorFile(std::move(f), path);
  }
  Avatar a = fromTensorFile(parseSafetensors(bytes.data(), bytes.size(), path), path);
  // One name everywhere: an avatar file's name is its stem (what hvr-server serves it as), not the
  // metadata name it was written with.
  if (std::string n = avatarNameFromPath(path); !n.empty()) a.cfg.name = n;
  return a;
}

std::string avatarNameFromPath(const std::string& path) {
  constexpr std::string_view kSuffix = ".avatar.safetensors";
  const std::string file = std::filesystem::path(path).filename().string();
  if (file.size() <= kSuffix.size() || !file.ends_with(kSuffix)) return "";
  return file.substr(0, file.size() - kSuffix.size());
}

std::array<float, 17> shellRegionMaxima(const std::vector<float>& perVertex,
                                        const std::vector<uint8_t>& region) {
  std::array<float, 17> out{};
  for (size_t v = 0; v < perVertex.size() && v < region.size(); ++v)
    out[region[v]] = std::max(out[region[v]], perVertex[v]);
  return out;
}

void Avatar::setShell(const ShellMargins& m) {
  if (m.perVertex.size() != size_t(numVertices() + 1))
    fail("shell margins: ", m.perVertex.size(), " values for ", numVertices() + 1,
         " proxy vertices");
  cfg.shell = m;
  nlohmann::json j;
  j["outside_dm_by_region"] = std::vector<float>(m.outside.begin(), m.outside.end());
  j["inside_dm"] = m.inside;
  j["opaque_fraction"] = m.opaqueFraction;
  j["how"] = m.how;
  j["interp_stride"] = m.interpStride;
  // 0.1, not 0.10000000149
  j["pixel_tolerance"] = std::round(double(m.pixelTolerance) * 1e6) / 1e6;
  j["bone_margin_dm"] = std::round(double(m.boneMargin) * 1e6) / 1e6;
  if (m.fastBf16 >= 0) j["fast_bf16"] = m.fastBf16 == 1;
  source.metadata["shell_margins"] = j.dump();
  source.tensors["hvr.shell_outside_dm"] =
      Tensor::fromFloat({int64_t(m.perVertex.size())}, m.perVertex.data());
}

void Avatar::save(const std::string& path) const {
  TensorFile f = source;
  f.metadata["format"] = "hvr.avatar/1";
  nlohmann::json loop = cfg.sealLoop;
  f.metadata["seal_loop"] = loop.dump();
  writeSafetensors(path, f);
}

}  // namespace hvr
