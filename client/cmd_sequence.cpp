// hvr sequence: a list of poses rendered on hvr-server (RenderSequence), one framing for all by
// default.
#include "client/commands.h"
#include "core/base/error.h"

namespace hvr::client {
namespace {

class SequenceCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand("sequence", "render a list of poses on hvr-server (RenderSequence)");
    cmd_->add_option("--server", a_.server, "HOST:PORT")->required();
    cmd_->add_option("--avatar", a_.avatar,
                     "server avatar name (default: the server's only avatar)");
    cmd_->add_option("--poses", poses_, "JSON array of pose objects, or JSON lines")
        ->required()
        ->check(CLI::ExistingFile);
    cmd_->add_option("--camera", a_.camera,
                     "camera JSON for every frame (default: automatic framing)");
    cmd_->add_option("--out-dir", out_, "output folder (frame_NNNNNN.exr)");
    cmd_->add_option("--sampling", a_.sampling, "reference or fast");
    cmd_->add_option("--precision", a_.precision, "GEMM precision: f32, bf16 or auto");
    cmd_->add_option("--size", a_.size, "automatic framing side");
    cmd_->add_option("--framing", a_.framing,
                     "automatic framing: one camera for all poses (union), the first pose's "
                     "(first), or each pose anew (each)")
        ->check(CLI::IsMember({"union", "first", "each"}))
        ->capture_default_str();
    cmd_->add_option("--seed", a_.seed, "part sample seed");
    cmd_->add_option("--encoding", a_.encoding, "zip, piz, none, dwaa or png");
    cmd_->add_option("--deadline", a_.deadline, "seconds");
    addStreamOutputOptions(cmd_, &a_);
  }
  std::vector<CLI::App*> remote() const override { return {cmd_}; }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    checkStreamFlags(cmd_, &a_);
    return remoteSequence(toRemote(a_), poses_, out_);
  }

 private:
  CLI::App* cmd_ = nullptr;
  RenderArgs a_;
  std::string poses_, out_ = "out/sequence";
};

}  // namespace

std::unique_ptr<Command> makeSequenceCommand() { return std::make_unique<SequenceCommand>(); }

}  // namespace hvr::client
