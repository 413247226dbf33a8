// hvr hd: the MANO-HD version of a hand model (subdivision, smoothing, wrist loop).
#include <cstdio>

#include "client/commands.h"
#include "core/base/error.h"
#include "core/hand/hand_model.h"
#include "core/hand/mano_hd.h"

namespace hvr::client {
namespace {

class HdCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand(
        "hd", "build the MANO-HD version of a hand model (subdivision, smoothing, wrist loop)");
    cmd_->add_option("input", hdIn, "*.hand.safetensors")->required()->check(CLI::ExistingFile);
    cmd_->add_option("-o,--out", hdOut, "output *.hand.safetensors")->required();
    cmd_->add_option("--levels", hdLevels, "subdivision levels")->check(CLI::Range(0, 3));
  }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    hvr::HandModel hd = hvr::buildManoHD(hvr::HandModel::load(hdIn), hdLevels);
    ensureParent(hdOut);
    hd.save(hdOut);
    std::printf("hvr hd: %s -> %s (%d vertices, %d faces, %zu-vertex wrist loop)\n", hdIn.c_str(),
                hdOut.c_str(), hd.numVertices(), int(hd.faces.rows()), hd.seal_loop.size());
    return 0;
  }

 private:
  CLI::App* cmd_ = nullptr;
  std::string hdIn, hdOut;
  int hdLevels = 2;
};

}  // namespace

std::unique_ptr<Command> makeHdCommand() { return std::make_unique<HdCommand>(); }

}  // namespace hvr::client
