// The hvr command line, one file per subcommand (client/cmd_*.cpp): each Command declares its
// options and does its work; main.cpp lists them in --help order, adds the transport-security
// options to the ones that talk to hvr-server and runs the one given. What several commands share
// is here: the render flags (RenderArgs) and the neural request they resolve to.
#pragma once
#include <CLI/CLI.hpp>

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "client/remote.h"
#include "proto/request.h"

namespace hvr::client {

class Command {
 public:
  virtual ~Command() = default;
  virtual void add(CLI::App& app) = 0;
  // The exit status when this command was the one given, else nullopt.
  virtual std::optional<int> run() = 0;
  // Its subcommands that talk to hvr-server (they get --tls-ca, --tls-cert, --tls-key,
  // --token-file).
  virtual std::vector<CLI::App*> remote() const { return {}; }
};

std::unique_ptr<Command> makeRenderCommand();
std::unique_ptr<Command> makeImportCommand();
std::unique_ptr<Command> makeBenchCommand();
std::unique_ptr<Command> makeMeshCommand();
std::unique_ptr<Command> makeHdCommand();
std::unique_ptr<Command> makeSequenceCommand();
std::unique_ptr<Command> makeLiveCommand();
std::unique_ptr<Command> makeAppearanceCommand();
std::unique_ptr<Command> makeBatchCommand();
std::unique_ptr<Command> makeEvalCommand();
std::unique_ptr<Command> makeAvatarsCommand();
std::unique_ptr<Command>
makeTrainDataCommands();  // synth, inside, prepare, masks (client/train_data.cpp)
std::unique_ptr<Command> makeCalibrateCommand();
std::unique_ptr<Command> makeInfoCommand();

// The flags of hvr render (and the render-like flags of bench, mesh, sequence, live and
// appearance).
struct RenderArgs {
  std::string mode, hand, avatar, pose, camera, out = "out/frame.exr", png, compression = "zip";
  int size = 256, threads = 0, hdLevels = 2;
  uint64_t seed = 0;
  // neural
  std::string precision = "auto";
  std::string sampling = "fast", referenceInput, albedoShift, albedoTarget, shadowBones;
  int fastSamples = 64;
  int interpStride = 0;         // 0 = the avatar's calibrated stride
  float pixelTolerance = -1.f;  // -1 = the avatar's calibrated image-space tolerance, 0 = off
  float boneMargin = -1.f;      // mm; -1 = the avatar's calibrated bone margin, 0 = off
  float lightScale = 1.f, distance = 0.5f;
  bool albedoClamp = false, boneOccupancy = false;
  // remote
  std::string server, appearance, encoding = "zip", framing = "union";
  std::vector<std::string> layers;
  bool half = false, pngPreviews = false;  // (pngPreviews: hvr sequence / live)
  double deadline = 300;
};

RemoteRender toRemote(const RenderArgs& a);
// Neural unless --mode mesh or a --hand asks for the mesh preview.
bool isNeural(const RenderArgs& ra);
bool parseSamplingOk(const std::string& s);
inline constexpr const char* kSizeWithCamera =
    "--size applies to automatic framing only (the --camera JSON sets the image size and pose)";
// A local --avatar: the file it names, or the shipped avatar of that name (`--avatar
// default_right`, the name hvr avatars and hvr-server use); an error listing the shipped names.
std::string localAvatarPath(const std::string& arg, const std::string& what = "--avatar");
// The neural request of the flags, resolved as hvr-server resolves it (client/render_args.cpp).
api::ResolvedFrame resolveNeural(const RenderArgs& a, const Avatar& av);
// hvr render / hvr bench: the fast-sampling A/B overrides (--interp-stride, --pixel-tolerance,
// --bone-margin).
void addFastSamplingOptions(CLI::App* sub, RenderArgs* a);
// hvr sequence / hvr live: the edit and output options they share, and their flag checks (conflicts
// named; the server's only avatar when --avatar is not given).
void addStreamOutputOptions(CLI::App* sub, RenderArgs* args);
void checkStreamFlags(CLI::App* sub, RenderArgs* args);
// hvr calibrate's work (also run by hvr import official --calibrate): out empty = in place.
int runCalibrate(const std::string& avatar, const std::string& out, int poses = 24,
                 int probes = 3000, uint64_t seed = 1);

}  // namespace hvr::client
