// hvr import gltf | official | mano: assets of other tools into hvr's formats.
#include <cstdio>
#include <fstream>
#include <limits>
#include <map>

#include <nlohmann/json.hpp>

#include "client/commands.h"
#include "core/base/error.h"
#include "core/base/json.h"
#include "core/formats/safetensors.h"
#include "core/hand/hand_model.h"
#include "core/hand/mano_hd.h"
#include "core/import/gltf_import.h"
#include "core/import/mano_import.h"
#include "core/import/official_import.h"

namespace hvr::client {
namespace {

// Writes an imported hand model and says what it holds.
int saveHand(const hvr::HandModel& m, const char* kind, const std::string& in,
             const std::string& out) {
  ensureParent(out);
  m.save(out);
  std::printf("hvr import %s: %s -> %s (%d vertices, %d faces, %d betas, side %s)\n", kind,
              in.c_str(), out.c_str(), m.numVertices(), int(m.faces.rows()), m.numBetas(),
              hvr::sideName(m.side));
  return 0;
}

class ImportCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    imp_ = app.add_subcommand("import", "convert assets into hvr formats");
    imp_->require_subcommand(1);
    gltf_ = imp_->add_subcommand("gltf",
                                 "skinned glTF/GLB hand (WebXR joint names) -> *.hand.safetensors");
    gltf_->add_option("input", gltfIn, "GLB or glTF file")->required()->check(CLI::ExistingFile);
    gltf_->add_option("-o,--out", gltfOut, "output hand model")->required();
    gltf_->add_option("--name", gltfName, "model name");
    gltf_->add_option("--license", gltfLicense, "licence notice stored in the metadata");

    off_ = imp_->add_subcommand(
        "official",
        "checkpoints of the original PyTorch code (latest.tar, pairof.ckpt, lbs_weights.pth)");
    off_->add_option("input", offIn, "latest.tar (the trainer's checkpoint)");
    off_->add_option("--pairof", offPairof,
                     "pairof.ckpt (PairOF pre-training weights) -> *.pairof.safetensors");
    off_->add_option(
        "--lbs-weights", offLbs,
        "lbs_weights.pth (a bare (V,16) tensor) -> MANO-HD *.hand.safetensors; needs --hand");
    off_->add_option("--hand", offHand, "base hand model for --lbs-weights");
    off_->add_option("-o,--out", offOut, "output file")->required();
    off_->add_option(
        "--set", offSet,
        "metadata override KEY=VALUE (sigma, soft_beta, bbox_padding, scale, pose_offset, ...)");
    off_->add_option("--config", offConfig, "JSON object of metadata overrides");
    off_->add_flag("--calibrate", offCalibrate,
                   "then run hvr calibrate on the imported avatar (fast sampling's shell margins)");

    mano_ = imp_->add_subcommand(
        "mano", "the user's own MANO_RIGHT.pkl / MANO_LEFT.pkl -> *.hand.safetensors");
    mano_->add_option("input", manoIn, "MANO pickle")->required()->check(CLI::ExistingFile);
    mano_->add_option("-o,--out", manoOut, "output hand model")->required();
    mano_->add_flag("--hd", manoHd, "write the MANO-HD (2 subdivisions) model");
    mano_->add_option("--name", manoName, "model name");
    mano_->add_option(
        "--tips", manoTips,
        "fingertip vertex ids thumb,index,middle,ring,pinky (default 744,333,444,555,672)");
    mano_->add_option("--side", manoSide, "0 right, 1 left (default: from the file name)")
        ->check(CLI::Range(0, 1));
  }
  std::optional<int> run() override {
    if (!*imp_) return std::nullopt;
    if (*gltf_) {
      hvr::GltfImportOptions o;
      o.name = gltfName;
      o.license = gltfLicense;
      hvr::HandModel m = hvr::importGltfHand(gltfIn, o);
      return saveHand(m, "gltf", gltfIn, gltfOut);
    }
    if (*off_) {
      ensureParent(offOut);
      if (!offPairof.empty()) {
        auto f = hvr::importPairofCheckpoint(offPairof);
        hvr::writeSafetensors(offOut, f);
        std::printf("hvr import official: %s -> %s (%zu PairOF tensors)\n", offPairof.c_str(),
                    offOut.c_str(), f.tensors.size());
        return 0;
      }
      if (!offLbs.empty()) {
        if (offHand.empty())
          hvr::fail(
              "--lbs-weights needs --hand BASE.hand.safetensors (the hand the weights were "
              "optimised for)");
        auto hd = hvr::importLbsWeights(offLbs, hvr::HandModel::load(offHand));
        hd.save(offOut);
        std::printf("hvr import official: %s + %s -> %s (%d vertices)\n", offLbs.c_str(),
                    offHand.c_str(), offOut.c_str(), hd.numVertices());
        return 0;
      }
      if (offIn.empty())
        hvr::fail("hvr import official needs latest.tar, --pairof or --lbs-weights");
      std::map<std::string, std::string> ov;
      if (!offConfig.empty()) {
        const nlohmann::json j = hvr::readJsonFile(offConfig, "--config");
        if (!j.is_object()) hvr::fail(offConfig, ": expected a JSON object of settings");
        for (auto& [k, v] : j.items()) ov[k] = v.is_string() ? v.get<std::string>() : v.dump();
      }
      for (auto& kv : offSet) {
        auto eq = kv.find('=');
        if (eq == std::string::npos || eq == 0) hvr::fail("--set '", kv, "' is not KEY=VALUE");
        ov[kv.substr(0, eq)] = kv.substr(eq + 1);
      }
      auto f = hvr::importOfficialAvatar(offIn, ov);
      hvr::writeSafetensors(offOut, f);
      std::printf("hvr import official: %s -> %s (%zu tensors, name %s)\n", offIn.c_str(),
                  offOut.c_str(), f.tensors.size(), f.meta("name").c_str());
      if (offCalibrate) return runCalibrate(offOut, "");
      std::printf(
          "  fast sampling needs its shell margins: hvr calibrate %s (or import with "
          "--calibrate)\n",
          offOut.c_str());
      return 0;
    }
    if (*mano_) {
      hvr::ManoImportOptions o;
      o.name = manoName;
      o.forceSide = manoSide;
      if (!manoTips.empty()) {
        const std::vector<int> tips =
            parseIntList(manoTips, "--tips", 0, std::numeric_limits<int>::max(), 5);
        std::copy(tips.begin(), tips.end(), o.tipIds.begin());
      }
      hvr::HandModel m = hvr::importManoPickle(manoIn, o);
      if (manoHd) m = hvr::buildManoHD(m, 2);
      return saveHand(m, "mano", manoIn, manoOut);
    }
    return 0;
  }

 private:
  CLI::App *imp_ = nullptr, *gltf_ = nullptr, *off_ = nullptr, *mano_ = nullptr;
  std::string gltfIn, gltfOut, gltfName, gltfLicense;
  std::string offIn, offOut, offPairof, offLbs, offHand, offConfig;
  bool offCalibrate = false;
  std::vector<std::string> offSet;
  std::string manoIn, manoOut, manoName, manoTips;
  bool manoHd = false;
  int manoSide = -1;
};

}  // namespace

std::unique_ptr<Command> makeImportCommand() { return std::make_unique<ImportCommand>(); }

}  // namespace hvr::client
