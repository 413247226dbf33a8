// hvr avatars: the avatars of a folder (default: the shipped ones) by the names hvr-server serves
// them, or a server's.
#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <vector>

#include "client/commands.h"
#include "core/avatar/avatar.h"
#include "core/base/default_assets.h"
#include "core/base/error.h"

namespace hvr::client {
namespace {

// hvr avatars (local): the names hvr-server would serve from this folder, with what each file
// holds.
int listLocalAvatars(const std::string& dir) {
  std::vector<std::string> files;
  std::error_code ec;
  for (auto& e : std::filesystem::directory_iterator(dir, ec))
    if (!hvr::avatarNameFromPath(e.path().filename().string()).empty())
      files.push_back(e.path().string());
  if (ec) hvr::fail("hvr avatars: cannot list ", dir, ": ", ec.message());
  std::sort(files.begin(), files.end());
  std::printf("%zu avatar(s) in %s (hvr-server --avatars %s serves them by these names)\n",
              files.size(), dir.c_str(), dir.c_str());
  for (auto& f : files) {
    try {
      const hvr::Avatar a = hvr::Avatar::load(f);
      std::printf(
          "  %-24s %-5s %6d vertices  fast sampling: %s\n", a.cfg.name.c_str(),
          hvr::sideName(a.cfg.side), a.numVertices(),
          a.cfg.shell.valid ? "calibrated shell" : "bone-box intervals (run hvr calibrate)");
    } catch (const std::exception& e) {
      std::printf("  %-24s refused: %s\n",
                  hvr::avatarNameFromPath(f.substr(f.find_last_of('/') + 1)).c_str(), e.what());
    }
  }
  return 0;
}

class AvatarsCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand(
        "avatars",
        "list avatars: a folder's *.avatar.safetensors (default: the shipped ones) or a server's");
    cmd_->add_option("--server", avatarsServer,
                     "HOST:PORT: list what hvr-server serves (ListAvatars)");
    cmd_->add_option("--dir", avatarsDir, "folder of *.avatar.safetensors")
        ->check(CLI::ExistingDirectory);
  }
  std::vector<CLI::App*> remote() const override { return {cmd_}; }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    if (!avatarsServer.empty()) return listRemoteAvatars(avatarsServer);
    return listLocalAvatars(avatarsDir);
  }

 private:
  CLI::App* cmd_ = nullptr;
  std::string avatarsServer,
      avatarsDir = std::filesystem::path(defaultAsset(kDefaultAvatarRel)).parent_path().string();
};

}  // namespace

std::unique_ptr<Command> makeAvatarsCommand() { return std::make_unique<AvatarsCommand>(); }

}  // namespace hvr::client
