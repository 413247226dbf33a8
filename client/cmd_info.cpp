// hvr info: what an asset file is (avatar, hand model, EXR/PNG output, PyTorch checkpoint),
// checked.
#include <algorithm>
#include <cstdio>

#include "client/commands.h"
#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/formats/safetensors.h"
#include "core/formats/torch_checkpoint.h"
#include "core/formats/zip_reader.h"
#include "core/hand/hand_model.h"
#include "core/image/image_io.h"
#include "core/render/neural_render.h"

namespace hvr::client {
namespace {

int runTorchInfo(const std::string& path) {
  using namespace hvr;
  PyRef root = loadTorchCheckpoint(path);
  std::printf("%s: PyTorch zip checkpoint, top level %s\n", path.c_str(), root->kindName());
  auto show = [](const PyRef& d, const std::string& indent) {
    size_t nt = 0;
    int64_t elems = 0;
    for (size_t i = 0; i + 1 < d->items.size(); i += 2) {
      const PyRef& k = d->items[i];
      const PyRef& v = d->items[i + 1];
      std::string key = k->kind == PyObj::Str ? k->s : std::string("<") + k->kindName() + ">";
      if (v->kind == PyObj::TensorK) {
        ++nt;
        elems += v->tensor->numel();
        std::printf("%s%-60s %-5s %s\n", indent.c_str(), key.c_str(), dtypeName(v->tensor->dtype),
                    shapeStr(v->tensor->shape).c_str());
      } else if (v->kind == PyObj::Int) {
        std::printf("%s%-60s int %lld\n", indent.c_str(), key.c_str(), (long long)v->i);
      } else {
        std::printf("%s%-60s %s (%zu items)\n", indent.c_str(), key.c_str(), v->kindName(),
                    v->items.size());
      }
    }
    if (nt) std::printf("%s%zu tensors, %lld elements\n", indent.c_str(), nt, (long long)elems);
  };
  if (root->kind == PyObj::TensorK) {
    std::printf("  bare tensor %s %s\n", dtypeName(root->tensor->dtype),
                shapeStr(root->tensor->shape).c_str());
    return 0;
  }
  if (root->kind != PyObj::Dict) return 0;
  show(root, "  ");
  for (const char* sub : {"network", "state_dict"})
    if (PyRef d = root->get(sub); d && d->kind == PyObj::Dict) {
      std::printf("  %s:\n", sub);
      show(d, "    ");
    }
  return 0;
}

int runInfo(const std::string& path) {
  using namespace hvr;
  {
    auto head = readFileBytes(path, size_t(16) << 30);
    if (looksLikeZip(head.data(), head.size()) || (head.size() > 1 && head[0] == 0x80))
      return runTorchInfo(path);
    auto starts = [&](std::initializer_list<uint8_t> magic) {
      return head.size() >= magic.size() && std::equal(magic.begin(), magic.end(), head.begin());
    };
    if (starts({0x76, 0x2f, 0x31,
                0x01})) {  // OpenEXR: the images hvr render / hvr-server / hvr batch write
      const Image img = readExr(path);
      std::printf("%s: OpenEXR image %dx%d, %zu channels:", path.c_str(), img.width, img.height,
                  img.channels.size());
      for (auto& c : img.channels) std::printf(" %s", c.name.c_str());
      std::printf("\n");
      for (auto& [k, v] : img.attributes)
        std::printf("  hvr/%-12s %s\n", k.c_str(),
                    v.size() > 160 ? (v.substr(0, 157) + "...").c_str() : v.c_str());
      if (img.hasCamera) std::printf("  worldToCamera and worldToNDC present\n");
      return 0;
    }
    if (starts({0x89, 'P', 'N', 'G'}) || starts({0xff, 0xd8, 0xff})) {
      const Image8 img = readImage8(path);
      std::printf("%s: %s image %dx%d, %d channels (8 bits)\n", path.c_str(),
                  head[0] == 0x89 ? "PNG" : "JPEG", img.width, img.height, img.channels);
      return 0;
    }
    // safetensors: an 8-byte little-endian header length, then a JSON header starting with '{'.
    if (head.size() < 9 || head[8] != '{') {
      std::string what = head.empty() ? "an empty file"
                         : head[0] == '{' || head[0] == '['
                             ? "JSON text (a pose, camera or job file?)"
                             : "not a format hvr knows";
      fail(path, ": not a safetensors asset, EXR, PNG, JPEG or PyTorch checkpoint (", what,
           "); hvr info reads *.avatar.safetensors, *.hand.safetensors, EXR/PNG outputs and "
           "latest.tar");
    }
  }
  TensorFile f = readSafetensors(path);
  std::string fmt = f.meta("format", "?");
  std::printf("%s: safetensors, format %s, %zu tensors\n", path.c_str(), fmt.c_str(),
              f.tensors.size());
  if (f.digestVerified)
    std::printf("  integrity: %s verified\n", f.meta(kDigestKey).c_str());
  else
    std::printf(
        "  integrity: WARNING: no %s digest (written by another tool or an older hvr), so "
        "corruption cannot be detected; "
        "writing it again with hvr adds one\n",
        kDigestKey);
  for (auto& [k, v] : f.metadata)
    if (k != "format")
      std::printf("  meta %-22s %s\n", k.c_str(),
                  v.size() > 120 ? (v.substr(0, 117) + "...").c_str() : v.c_str());
  for (auto& [k, t] : f.tensors)
    std::printf("  %-56s %-5s %s\n", k.c_str(), dtypeName(t.dtype), shapeStr(t.shape).c_str());
  if (fmt.rfind("hvr.avatar", 0) == 0) {
    Avatar a = Avatar::fromTensorFile(f, path);
    std::printf(
        "  check: avatar valid (%d MANO-HD vertices, %zu anchors, shadow input %d, side %s, sigma "
        "%g, soft_beta %g, %d ray samples)\n",
        a.numVertices(), a.anchorFaces.size(), a.self.shadow[0].in(), sideName(a.cfg.side),
        a.cfg.sigma, a.cfg.softBeta, a.cfg.nRaySamples);
    if (a.cfg.shell.valid) {
      float lo = 1e9f, hi = 0;
      for (float v : a.cfg.shell.outside) lo = std::min(lo, v), hi = std::max(hi, v);
      std::printf(
          "  fast sampling: calibrated proxy shell, %.1f-%.1f mm outside (wrist cap %.1f mm), "
          "inside depth %.0f mm, interpolation stride %d%s, "
          "pixel tolerance %g%s, bone margin %g mm%s; --precision auto: %s\n",
          100 * lo, 100 * hi, 100 * a.cfg.shell.outside[16], 100 * a.cfg.shell.inside,
          a.cfg.shell.interpStride, a.cfg.shell.interpStride > 1 ? "" : " (off)",
          a.cfg.shell.pixelTolerance, a.cfg.shell.pixelTolerance > 0 ? "" : " (off)",
          100 * a.cfg.shell.boneMargin, a.cfg.shell.boneMargin > 0 ? "" : " (off)",
          autoPrecisionText(a.cfg.shell.fastBf16));
    } else {
      std::printf(
          "  fast sampling: no shell margins (run hvr calibrate); falls back to bone-box "
          "intervals\n");
    }
  }
  if (fmt.rfind("hvr.hand", 0) == 0) {
    HandModel m = HandModel::fromTensorFile(f, path);
    std::printf(
        "  check: hand model valid (%d vertices, %d faces, %d betas, side %s, %zu-vertex wrist "
        "loop)\n",
        m.numVertices(), int(m.faces.rows()), m.numBetas(), sideName(m.side), m.seal_loop.size());
  }
  return 0;
}

class InfoCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand("info", "summarise an asset file");
    cmd_->add_option("file", path_)->required()->check(CLI::ExistingFile);
    cmd_->add_flag("--write-digest", writeDigest_,
                   "safetensors written by another tool: check that it loads, then rewrite it "
                   "(atomically) with hvr's integrity digest");
  }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    if (writeDigest_) {
      hvr::TensorFile f = hvr::readSafetensors(path_);  // a digest it has is checked here
      const std::string fmt = f.meta("format");
      if (fmt.rfind("hvr.avatar", 0) == 0) hvr::Avatar::fromTensorFile(f, path_);
      if (fmt.rfind("hvr.hand", 0) == 0) hvr::HandModel::fromTensorFile(f, path_);
      hvr::writeSafetensors(path_, f);
      std::printf("%s: wrote %s\n", path_.c_str(), hvr::tensorFileDigest(f).c_str());
    }
    return runInfo(path_);
  }

 private:
  CLI::App* cmd_ = nullptr;
  std::string path_;
  bool writeDigest_ = false;
};

}  // namespace

std::unique_ptr<Command> makeInfoCommand() { return std::make_unique<InfoCommand>(); }

}  // namespace hvr::client
