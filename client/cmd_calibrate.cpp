// hvr calibrate: an avatar's fast-sampling shell margins, interpolation settings and bone margin,
// measured and stored.
#include <chrono>
#include <cstdio>
#include <optional>

#include "client/commands.h"
#include "client/progress.h"
#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/render/neural_render.h"
#include "core/render/proxy_shell.h"

namespace hvr::client {
namespace {

using Clock = std::chrono::steady_clock;

struct CalibrateArgs {
  std::string avatar, out;
  int poses = 24, probes = 3000;
  uint64_t seed = 1;
};

int runCalibrateArgs(const CalibrateArgs& c) {
  using namespace hvr;
  const bool isSafetensors =
      c.avatar.size() > 12 && c.avatar.substr(c.avatar.size() - 12) == ".safetensors";
  const std::string out = c.out.empty() ? c.avatar : c.out;
  if (!isSafetensors && c.out.empty())
    fail(
        "hvr calibrate: ", c.avatar,
        " is not an *.avatar.safetensors; give -o NAME.avatar.safetensors for the calibrated copy");
  auto t0 = Clock::now();
  Avatar av = Avatar::load(c.avatar);
  CalibrateOptions opt;
  opt.poses = c.poses;
  opt.probesPerPose = c.probes;
  opt.seed = c.seed;
  std::optional<hvr::client::Progress> bar;
  opt.progress = [&](int done, int total) {
    if (!bar) bar.emplace("hvr calibrate: shell, poses", size_t(total));
    bar->update(size_t(done));
  };
  ShellMargins m = calibrateShell(av, opt);
  av.setShell(m);
  bar.reset();
  {
    const InterpCalibration ic = calibrateInterpolation(av, 6, 4, 50.0, [&](int done, int total) {
      if (!bar) bar.emplace("hvr calibrate: interpolation, renders", size_t(total));
      bar->update(size_t(done));
    });
    bar.reset();
    m.interpStride = ic.stride;
    m.pixelTolerance = ic.pixelTolerance;
    m.boneMargin = ic.boneMargin;
    m.fastBf16 = ic.fastBf16;
    m.how += "; " + ic.how;
    av.setShell(m);
  }
  ensureParent(out);
  av.save(out);
  static const char* names[17] = {"wrist/palm", "index1", "index2", "index3", "middle1",  "middle2",
                                  "middle3",    "pinky1", "pinky2", "pinky3", "ring1",    "ring2",
                                  "ring3",      "thumb1", "thumb2", "thumb3", "wrist cap"};
  std::printf(
      "hvr calibrate: %s -> %s (%.1f s)\n  shell outside the proxy, largest per region (mm):",
      c.avatar.c_str(), out.c_str(), msSince(t0) / 1000);
  for (int r = 0; r < 17; ++r)
    std::printf("%s %s %.1f", r ? "," : "", names[r], 100.f * m.outside[size_t(r)]);
  std::printf(
      "\n  inside depth to transmittance < 1e-4: %.0f mm (reached at %.0f %% of the probes)\n  "
      "dense-phase interpolation stride %d\n"
      "  image-space pixel tolerance %g%s\n  bone margin %g mm%s\n  --precision auto: %s\n  %s\n",
      100.f * m.inside, 100.f * m.opaqueFraction, m.interpStride, m.pixelTolerance,
      m.pixelTolerance > 0 ? "" : " (off)", 100.f * m.boneMargin, m.boneMargin > 0 ? "" : " (off)",
      autoPrecisionText(m.fastBf16), m.how.c_str());
  return 0;
}

class CalibrateCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand(
        "calibrate",
        "measure an avatar's fast-sampling shell margins from its occupancy field and store them");
    cmd_->add_option(
            "avatar", c_.avatar,
            "avatar (*.avatar.safetensors, updated in place unless -o; or a latest.tar with -o)")
        ->required()
        ->check(CLI::ExistingFile);
    cmd_->add_option("-o,--out", c_.out, "write the calibrated avatar here");
    cmd_->add_option("--poses", c_.poses,
                     "calibration poses (rest, 8 pose-prior key poses, then prior samples)")
        ->check(CLI::Range(1, 1000));
    cmd_->add_option("--probes", c_.probes, "probed vertices per pose")
        ->check(CLI::Range(1, 1000000));
    cmd_->add_option("--seed", c_.seed, "seed of the probe selection and part samples");
  }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    return runCalibrateArgs(c_);
  }

 private:
  CLI::App* cmd_ = nullptr;
  CalibrateArgs c_;
};

}  // namespace

std::unique_ptr<Command> makeCalibrateCommand() { return std::make_unique<CalibrateCommand>(); }

int runCalibrate(const std::string& avatar, const std::string& out, int poses, int probes,
                 uint64_t seed) {
  return runCalibrateArgs(CalibrateArgs{avatar, out, poses, probes, seed});
}

}  // namespace hvr::client
