// hvr live: poses streamed from stdin to hvr-server (RenderLive); the newest pose wins.
#include "client/commands.h"
#include "core/base/error.h"

namespace hvr::client {
namespace {

class LiveCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand(
        "live", "stream poses (JSON lines on stdin) to hvr-server (RenderLive); newest pose wins");
    cmd_->add_option("--server", a_.server, "HOST:PORT")->required();
    cmd_->add_option("--avatar", a_.avatar,
                     "server avatar name (default: the server's only avatar)");
    cmd_->add_option("--camera", a_.camera, "camera JSON");
    cmd_->add_option("--out-dir", out_, "output folder (pose_NNNNNN.exr)");
    cmd_->add_option("--sampling", a_.sampling, "reference or fast");
    cmd_->add_option("--precision", a_.precision, "GEMM precision: f32, bf16 or auto");
    cmd_->add_option("--rate", rate_,
                     "send the stdin poses at this many per second (0 = as they come)")
        ->check(CLI::Range(0.0, 1000.0));
    cmd_->add_option("--preview", preview_,
                     "progressive: each new pose first at 1/N of the resolution, then full unless "
                     "a newer pose came (0 or 1 = full frames only)")
        ->check(CLI::Range(0, 8));
    cmd_->add_option("--size", a_.size, "automatic framing side");
    cmd_->add_option("--deadline", a_.deadline, "seconds for the whole stream");
    addStreamOutputOptions(cmd_, &a_);
    cmd_->add_option("--encoding", a_.encoding, "zip, piz, none, dwaa or png");
  }
  std::vector<CLI::App*> remote() const override { return {cmd_}; }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    checkStreamFlags(cmd_, &a_);
    RemoteRender r = toRemote(a_);
    r.rate = rate_;
    r.preview = preview_;
    return remoteLive(r, out_);
  }

 private:
  CLI::App* cmd_ = nullptr;
  RenderArgs a_;
  std::string out_ = "out/live";
  double rate_ = 0;
  int preview_ = 2;  // progressive by default: what reaches an interactive rate on 2 cores
};

}  // namespace

std::unique_ptr<Command> makeLiveCommand() { return std::make_unique<LiveCommand>(); }

}  // namespace hvr::client
