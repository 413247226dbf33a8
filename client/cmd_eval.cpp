// hvr eval: PSNR and SSIM of renders against ground truth, as the reference evaluates (8-bit, full
// frame).
#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <vector>

#include "client/commands.h"
#include "core/base/error.h"
#include "core/image/image_io.h"
#include "core/image/metrics.h"

namespace hvr::client {
namespace {

class EvalCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    cmd_ = app.add_subcommand(
        "eval",
        "PSNR and SSIM (reference evaluation: 8-bit, full frame) of renders against ground truth");
    cmd_->add_option("--pred", evalPred, "folder of rendered frames (*.exr, *.png)")
        ->required()
        ->check(CLI::ExistingDirectory);
    cmd_->add_option("--gt", evalGt,
                     "folder of ground-truth images with the same stems (*.png, *.jpg, *.exr)")
        ->required()
        ->check(CLI::ExistingDirectory);
  }
  std::optional<int> run() override {
    if (!*cmd_) return std::nullopt;
    std::vector<std::filesystem::path> preds;
    for (auto& e : std::filesystem::directory_iterator(evalPred))
      if (e.path().extension() == ".exr" || e.path().extension() == ".png")
        preds.push_back(e.path());
    std::sort(preds.begin(), preds.end());
    double sp = 0, ss = 0;
    int n = 0;
    for (auto& p : preds) {
      std::string gt;
      for (const char* ext : {".png", ".jpg", ".exr"}) {
        auto c = std::filesystem::path(evalGt) / (p.stem().string() + ext);
        if (std::filesystem::exists(c)) {
          gt = c.string();
          break;
        }
      }
      if (gt.empty()) {
        std::fprintf(stderr, "hvr eval: no ground truth for %s\n", p.filename().c_str());
        continue;
      }
      hvr::RgbImage a = hvr::quantize8(hvr::readRgb(p.string())),
                    b = hvr::quantize8(hvr::readRgb(gt));
      const double ps = hvr::psnr(a, b), si = hvr::ssim(a, b);
      std::printf("%-32s PSNR %7.3f dB  SSIM %.4f\n", p.filename().c_str(), ps, si);
      sp += ps;
      ss += si;
      ++n;
    }
    if (n == 0) hvr::fail("hvr eval: no frame pairs found");
    std::printf(
        "mean over %d frames: PSNR %.3f dB, SSIM %.4f (LPIPS needs VGG weights: not computed)\n", n,
        sp / n, ss / n);
    return 0;
  }

 private:
  CLI::App* cmd_ = nullptr;
  std::string evalPred, evalGt;
};

}  // namespace

std::unique_ptr<Command> makeEvalCommand() { return std::make_unique<EvalCommand>(); }

}  // namespace hvr::client
