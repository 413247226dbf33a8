#include "core/import/official_import.h"

#include <algorithm>
#include <nlohmann/json.hpp>

#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/formats/torch_checkpoint.h"
#include "core/hand/mano_hd.h"

namespace hvr {

const std::vector<std::string>& avatarMetadataKeys() {
  static const std::vector<std::string> k = {"name",
                                             "side",
                                             "sigma",
                                             "soft_beta",
                                             "bbox_padding",
                                             "scale",
                                             "pose_offset",
                                             "center_joint",
                                             "knn",
                                             "n_tight",
                                             "n_extended",
                                             "n_ray_samples",
                                             "ray_box_offset",
                                             "ray_box_test_pad",
                                             "distal_ids",
                                             "seal_loop",
                                             "flat_hand_mean",
                                             "config",
                                             "source"};
  return k;
}

TensorFile importOfficialAvatar(const std::string& path,
                                const std::map<std::string, std::string>& overrides) {
  PyRef root = loadTorchCheckpoint(path);
  PyRef net = root;
  if (root->kind == PyObj::Dict && root->get("network"))
    net = root->get("network");
  else if (root->kind == PyObj::Dict && root->get("state_dict"))
    net = root->get("state_dict");
  TensorFile f = stateDictToTensorFile(net, path);
  if (f.tensors.empty())
    fail(path, ": no tensors found (expected latest.tar with a 'network' state_dict)");
  // Strip a DataParallel "module." prefix.
  bool allModule = std::all_of(f.tensors.begin(), f.tensors.end(),
                               [](auto& kv) { return kv.first.rfind("module.", 0) == 0; });
  if (allModule) {
    TensorFile g;
    for (auto& [k, t] : f.tensors) g.tensors[k.substr(7)] = t;
    f.tensors.swap(g.tensors);
  }
  foldWeightNorm(&f);
  for (auto& [k, v] : overrides) {
    const auto& keys = avatarMetadataKeys();
    if (std::find(keys.begin(), keys.end(), k) == keys.end())
      fail("metadata override '", k, "' is not an avatar setting");
    f.metadata[k] = v;
  }
  if (PyRef it = root->kind == PyObj::Dict ? root->get("iter") : nullptr;
      it && it->kind == PyObj::Int)
    f.metadata["source_iter"] = std::to_string(it->i);
  if (!f.metadata.count("source")) f.metadata["source"] = "hvr import official " + path;
  fillDefaultAvatarMetadata(&f);
  Avatar a = Avatar::fromTensorFile(f, path);  // validates every tensor against the architecture
  f.metadata["seal_loop"] = nlohmann::json(a.cfg.sealLoop).dump();
  return f;
}

TensorFile importPairofCheckpoint(const std::string& path) {
  PyRef root = loadTorchCheckpoint(path);
  PyRef sd = root->kind == PyObj::Dict && root->get("state_dict") ? root->get("state_dict") : root;
  TensorFile in = stateDictToTensorFile(sd, path), out;
  for (auto& [k, t] : in.tensors) {
    size_t pos = std::string::npos;
    for (const char* anchor : {"part_encoder.", "local_encoder.", "decoder.", "partitioner."}) {
      auto p = k.find(anchor);
      if (p != std::string::npos && (p == 0 || k[p - 1] == '.')) pos = std::min(pos, p);
    }
    if (k == "connect" || (k.size() > 8 && k.substr(k.size() - 8) == ".connect"))
      pos = k.size() - 7;
    if (pos == std::string::npos) continue;  // optimizer / lightning bookkeeping
    out.tensors[k.substr(pos)] = t;
  }
  // Validate the networks' layer shapes.
  auto need = [&](const std::string& key, std::vector<int64_t> shape) {
    out.get(key, shape, path);
  };
  for (const char* enc : {"part_encoder", "local_encoder"}) {
    const std::string p = enc;
    need(p + ".fc_pos.weight", {128, p == "part_encoder" ? 6 : 67});
    for (const char* b : {"block_0", "block_1", "block_3", "block_4"}) {
      need(p + "." + b + ".fc_0.weight", {64, 128});
      need(p + "." + b + ".fc_1.weight", {64, 64});
      need(p + "." + b + ".shortcut.weight", {64, 128});
    }
    need(p + ".fc_c.weight", {64, 64});
  }
  need("decoder.lin0.weight", {128, 64});
  need("decoder.lin1.weight", {64, 128});
  need("decoder.lin2.weight", {128, 128});
  need("decoder.lin3.weight", {128, 128});
  need("decoder.lin4.weight", {1, 128});
  out.metadata["format"] = "hvr.pairof/1";
  out.metadata["source"] = "hvr import official --pairof " + path;
  return out;
}

HandModel importLbsWeights(const std::string& path, const HandModel& base, int levels) {
  PyRef root = loadTorchCheckpoint(path);
  if (root->kind != PyObj::TensorK)
    fail(path, ": expected a bare tensor (lbs_weights.pth), found a ", root->kindName());
  HandModel hd = buildManoHD(base, levels);
  const Tensor& t = *root->tensor;
  if (t.shape.size() != 2 || t.shape[0] != hd.numVertices() || t.shape[1] != 16)
    fail(path, ": lbs weights have shape ", shapeStr(t.shape), ", expected (", hd.numVertices(),
         ", 16) for this hand's MANO-HD");
  auto w = t.toFloat();
  hd.weights = Eigen::Map<MatXf>(w.data(), hd.numVertices(), 16);
  hd.name = base.name + "-hd-lbs";
  try {
    hd.validate();
  } catch (const Error& e) {
    fail(path, ": ", e.what());
  }
  return hd;
}

}  // namespace hvr
