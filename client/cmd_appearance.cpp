// hvr appearance create | list | get | delete: texture edits stored on hvr-server.
#include "client/commands.h"
#include "core/base/error.h"

namespace hvr::client {
namespace {

class AppearanceCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand("appearance",
                              "texture edits stored on hvr-server: create | list | get | delete");
    cmd_->add_option("verb", verb_, "create, list, get or delete")
        ->required()
        ->check(CLI::IsMember({"create", "list", "get", "delete"}));
    cmd_->add_option("id", id_, "appearance id (get, delete)");
    cmd_->add_option("--server", a_.server, "HOST:PORT")->required();
    cmd_->add_option("--avatar", a_.avatar, "avatar name (create; list filter)");
    cmd_->add_option("--light-scale", a_.lightScale, "illumination x s");
    cmd_->add_option("--albedo-shift", a_.albedoShift, "RGB delta r,g,b");
    cmd_->add_option("--albedo-target", a_.albedoTarget, "target mean albedo r,g,b");
    cmd_->add_flag("--albedo-clamp", a_.albedoClamp, "clamp the edited albedo");
    cmd_->add_option("--shadow-bones", a_.shadowBones,
                     "bones whose directed occupancy is zeroed, e.g. 13,14,15");
  }
  std::vector<CLI::App*> remote() const override { return {cmd_}; }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    if ((verb_ == "get" || verb_ == "delete") && id_.empty())
      fail("appearance ", verb_, " needs an id");
    if (verb_ == "create" && a_.avatar.empty()) fail("appearance create needs --avatar");
    return appearanceCommand(a_.server, verb_, a_.avatar, id_, toRemote(a_));
  }

 private:
  CLI::App* cmd_ = nullptr;
  RenderArgs a_;
  std::string verb_, id_;
};

}  // namespace

std::unique_ptr<Command> makeAppearanceCommand() { return std::make_unique<AppearanceCommand>(); }

}  // namespace hvr::client
