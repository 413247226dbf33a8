// hvr: the command-line tool. Each subcommand lives in its own file (client/cmd_*.cpp,
// client/commands.h); this lists them in --help order, gives the ones that talk to hvr-server the
// transport-security options, and runs the one given.
#include <CLI/CLI.hpp>

#include <cstdio>
#include <memory>
#include <vector>

#include "client/commands.h"
#include "client/remote.h"
#include "core/base/version.h"

int main(int argc, char** argv) {
  using namespace hvr::client;
  CLI::App app{"hvr: CPU renderer for HandAvatar-style neural hand avatars"};
  app.set_version_flag("--version", "hvr " + hvr::versionString());
  app.option_defaults()->always_capture_default();  // --help shows every option's default
  app.require_subcommand(1);
  std::vector<std::unique_ptr<Command>> commands;
  for (auto make : {makeRenderCommand, makeImportCommand, makeBenchCommand, makeMeshCommand,
                    makeHdCommand, makeSequenceCommand, makeLiveCommand, makeAppearanceCommand,
                    makeBatchCommand, makeEvalCommand, makeAvatarsCommand, makeTrainDataCommands,
                    makeCalibrateCommand, makeInfoCommand})
    commands.push_back(make());
  for (auto& c : commands) c->add(app);
  // Transport security of every command that talks to hvr-server.
  ClientSecurity sec;
  for (auto& c : commands)
    for (CLI::App* sub : c->remote()) {
      sub->add_option("--tls-ca", sec.tlsCa,
                      "PEM CA bundle: connect with TLS and verify the server")
          ->envname("HVR_TLS_CA")
          ->check(CLI::ExistingFile);
      sub->add_option("--tls-cert", sec.tlsCert, "PEM client certificate (mTLS; implies TLS)")
          ->envname("HVR_TLS_CERT")
          ->check(CLI::ExistingFile);
      sub->add_option("--tls-key", sec.tlsKey, "PEM private key of --tls-cert")
          ->envname("HVR_TLS_KEY")
          ->check(CLI::ExistingFile);
      sub->add_option("--token-file", sec.tokenFile, "file whose first line is the bearer token")
          ->envname("HVR_TOKEN_FILE")
          ->check(CLI::ExistingFile);
    }
  CLI11_PARSE(app, argc, argv);
  try {
    setClientSecurity(sec);
    for (auto& c : commands)
      if (std::optional<int> rc = c->run()) return *rc;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "hvr: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
