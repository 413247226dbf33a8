// hvr bench: one neural frame per stage against the GEMM peak measured here (docs/performance.md).
#include <sys/resource.h>
#include <tbb/parallel_for.h>
#include <tbb/partitioner.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <map>

#include <nlohmann/json.hpp>

#include "client/commands.h"
#include "core/avatar/avatar.h"
#include "core/base/default_assets.h"
#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/geometry/camera.h"
#include "core/image/metrics.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"
#include "kernels/gemm.h"

namespace hvr::client {
namespace {

using Clock = std::chrono::steady_clock;

std::string cpuModel() {
  std::ifstream f("/proc/cpuinfo");
  std::string line;
  while (std::getline(f, line))
    if (line.rfind("model name", 0) == 0) {
      const auto c = line.find(':');
      if (c != std::string::npos) return line.substr(c + 2);
    }
  return "unknown CPU";
}

double peakRssMb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return double(u.ru_maxrss) / 1024.0;  // Linux: kilobytes
}

int runBench(RenderArgs a, const std::string& threadList, bool json, const std::string& sampling,
             int repeat) {
  using namespace hvr;
  if (a.avatar.empty()) a.avatar = hvr::defaultAsset(hvr::kDefaultAvatarRel);
  if (a.pose.empty() && a.referenceInput.empty()) a.pose = hvr::defaultAsset(hvr::kDefaultPoseRel);
  Avatar av = Avatar::load(hvr::client::localAvatarPath(a.avatar));
  const std::vector<int> threads = hvr::client::parseIntList(threadList, "--threads-list", 1, 256);
  // What the GEMMs can do here: the best of the network's layer shapes (batch 512), per precision,
  // with every thread of the arena running its own GEMM as the renderer does.
  auto peak = [&](kern::Precision prec, int nt) {
    std::vector<double> rate(size_t(nt), 0.0);
    double best = 0;
    // The better of oneDNN and (bf16 on AVX512-BF16) hvr's own kernel: efficiency is stated against
    // the fastest GEMM this machine ran, not against the library the render happened to use.
    for (kern::GemmBackend be : {kern::GemmBackend::Dnnl, kern::GemmBackend::Hvr}) {
      if (be == kern::GemmBackend::Hvr && kern::bestBackend(prec) != kern::GemmBackend::Hvr)
        continue;
      for (auto [K, N] : {std::pair{128, 128}, {256, 256}}) {
        tbb::parallel_for(
            0, nt,
            [&](int i) {
              rate[size_t(i)] = kern::measureGemmGflops({be, prec}, 512, K, N);
            },
            tbb::static_partitioner());
        double sum = 0;
        for (double r : rate) sum += r;
        best = std::max(best, sum);
      }
    }
    return best;
  };
  nlohmann::json out;
  out["cpu"] = cpuModel();
  out["gemm_isa"] = kern::gemmIsa();
  out["native_bf16"] = kern::nativeBf16();
  out["avatar"] = av.cfg.name;
  out["input"] = a.referenceInput.empty() ? a.pose : a.referenceInput;
  if (!json)
    std::printf(
        "hvr bench: avatar %s (%d vertices), %s\n  CPU %s; GEMMs: %s\n", av.cfg.name.c_str(),
        av.numVertices(), a.referenceInput.empty() ? a.pose.c_str() : a.referenceInput.c_str(),
        out["cpu"].get<std::string>().c_str(),
        (kern::describe({kern::bestBackend(kern::Precision::F32), kern::Precision::F32}) + ", " +
         kern::describe({kern::bestBackend(kern::Precision::BF16), kern::Precision::BF16}))
            .c_str());
  for (int nt : threads) {
    tbb::task_arena arena(nt);
    auto body = [&] {
      nlohmann::json run;
      run["threads"] = nt;
      const double pf32 = peak(kern::Precision::F32, nt),
                   pbf16 = kern::nativeBf16() ? peak(kern::Precision::BF16, nt) : 0.0;
      run["gemm_peak_gflops"] = {{"f32", pf32}, {"bf16", pbf16}};
      api::ResolvedFrame req = resolveNeural(a, av);
      std::vector<Sampling> modes;
      if (sampling != "fast") modes.push_back(Sampling::Reference);
      if (sampling != "reference") modes.push_back(Sampling::Fast);
      // One frame state per precision the modes resolve to (a fast bf16 render's state is built in
      // bf16, as frameStateFor builds it); the table shows the last one's stages.
      std::map<kern::Precision, FrameState> states;
      double tFrame = 0;
      for (Sampling mode : modes) {
        FrameInput in = HandSide(av, req.input, req.side)
                            .stateInput();  // (the other hand: timed in its mirrored world)
        in.precision = resolveGemm(av, mode, req.params.precision).precision;
        if (states.count(in.precision)) continue;
        auto t0 = Clock::now();
        states.emplace(in.precision, buildFrame(av, in));
        tFrame = msSince(t0);
      }
      const FrameState& shown = states.rbegin()->second;
      api::placeCamera(av, shown, &req);
      const auto& ft = shown.timings;
      const char* shownPrecision = kern::precisionName(shown.input.precision);
      run["frame_state_precision"] = shownPrecision;
      run["width"] = req.params.cam.width;
      run["height"] = req.params.cam.height;
      run["frame_state_ms"] = tFrame;
      if (!json) {
        std::printf(
            "\n[%d thread%s] %dx%d; measured GEMM peak (best of oneDNN and hvr's kernel, batch "
            "512, one GEMM per thread): f32 %.0f GFLOP/s, bf16 %s\n",
            nt, nt > 1 ? "s" : "", req.params.cam.width, req.params.cam.height, pf32,
            pbf16 > 0 ? (std::to_string(int(pbf16 + 0.5)) + " GFLOP/s").c_str()
                      : "n/a (no native bf16)");
        std::printf("  %-26s %10s %10s %9s %10s %9s %7s\n", "stage", "ms", "samples", "per ray",
                    "GMAC", "GFLOP/s", "% peak");
      }
      double peakNow = pf32;  // M_shape is f32 in every state; Q_part follows the state
      int64_t raysNow = 0;
      nlohmann::json* stages = nullptr;
      auto row = [&](const char* name, double ms, long long samples, double macs,
                     bool wall = false) {
        const double gf = ms > 0 ? 2.0 * macs / (ms * 1e6) : 0.0;
        // CPU milliseconds are summed over threads: per-thread rate against the per-thread peak.
        const double frac = macs > 0 && peakNow > 0 ? gf / (wall ? peakNow : peakNow / nt) : 0.0;
        const double perRay = raysNow > 0 && samples > 0 ? double(samples) / double(raysNow) : 0.0;
        if (!json) {
          std::printf("  %-26s %10.1f %10lld %9s %10.3f %9.1f %7s\n", name, ms, samples,
                      perRay > 0 ? std::to_string(perRay).substr(0, 5).c_str() : "", macs * 1e-9,
                      gf, frac > 0 ? (std::to_string(int(100 * frac + 0.5)) + " %").c_str() : "");
        }
        if (stages)
          (*stages)[name] = {{"ms", ms},
                             {"samples", samples},
                             {"samples_per_ray", perRay},
                             {"gmac", macs * 1e-9},
                             {"gflops", gf},
                             {"peak_fraction", frac}};
      };
      nlohmann::json frameStages;
      stages = &frameStages;
      row("frame: M_shape (wall)", ft.deformMs, av.numVertices(), ft.deformMacs, true);
      row("frame: LBS + boxes (wall)", ft.lbsMs, av.numVertices(), 0, true);
      if (shown.input.precision == kern::Precision::BF16) peakNow = pbf16;
      row("frame: Q_part codes (wall)", ft.encodeMs, 16LL * (av.cfg.nTight + av.cfg.nExtended),
          ft.encodeMacs, true);
      row("frame: anchors + k-NN (wall)", ft.anchorsMs, (long long)shown.anchors.rows(), 0, true);
      run["frame_stages"] = frameStages;
      if (!json) std::printf("  frame state wall %.1f ms (%s)\n", tFrame, shownPrecision);
      std::vector<float> refRgb, refAlpha;
      for (Sampling mode : modes) {
        NeuralRenderParams p = req.params;
        p.sampling = mode;
        FrameState& fs = states.at(resolveGemm(av, mode, p.precision).precision);
        // --repeat: the same frame N times (same bytes each time); the table shows the last run's
        // stages and the wall time's median and minimum over the runs.
        std::vector<double> walls;
        NeuralFrame fr;
        for (int r = 0; r < repeat; ++r) {
          auto fresh = std::make_shared<FrameScenes>();  // as for a new pose: the Embree scenes are
                                                         // made again
          fresh->pool = fs.scenes->pool;  // (refitted from the avatar's pool, as a new pose's are)
          fs.scenes = fresh;
          fr = renderNeural(av, fs, p);
          walls.push_back(fr.stats.wallMs);
        }
        std::sort(walls.begin(), walls.end());
        const double wallMedian = walls[walls.size() / 2], wallMin = walls.front();
        const auto& st = fr.stats;
        const bool bf = st.gemm.find(" bf16 ") != std::string::npos;  // "onednn bf16 <isa>"
        peakNow = bf ? pbf16 : pf32;
        raysNow = st.validRays;
        const char* mname = mode == Sampling::Reference ? "reference" : "fast";
        if (!json)
          std::printf(
              "  -- %s sampling (%s): wall %.1f ms, %lld valid rays (%lld interpolated, %lld "
              "shaded at their neighbours' geometry), %lld samples, %lld pair evals, %lld shaded\n",
              mname, st.gemm.c_str(), st.wallMs, (long long)st.validRays,
              (long long)st.interpolatedPixels, (long long)st.geometryShadedPixels,
              (long long)st.samples, (long long)st.pairEvals, (long long)st.shaded);
        if (!json && repeat > 1)
          std::printf("  %d runs: wall median %.1f ms, min %.1f ms\n", repeat, wallMedian, wallMin);
        if (!json)
          std::printf(
              "  wall: setup %.1f, first pass %.1f, proxy trace %.1f, finer passes %.1f, film %.1f "
              "ms\n",
              st.setupMs, st.firstPassMs, st.proxyMs, st.finerPassesMs, st.filmMs);
        nlohmann::json m{{"gemm", st.gemm},
                         {"wall_ms", st.wallMs},
                         {"runs", repeat},
                         {"wall_ms_median", wallMedian},
                         {"wall_ms_min", wallMin},
                         {"valid_rays", st.validRays},
                         {"interpolated_pixels", st.interpolatedPixels},
                         {"geometry_shaded_pixels", st.geometryShadedPixels},
                         {"samples", st.samples},
                         {"pair_evals", st.pairEvals},
                         {"shaded", st.shaded},
                         {"wall_phases_ms",
                          {{"setup", st.setupMs},
                           {"first_pass", st.firstPassMs},
                           {"proxy_trace", st.proxyMs},
                           {"finer_passes", st.finerPassesMs},
                           {"film", st.filmMs}}}};
        nlohmann::json ms;
        stages = &ms;
        row("rays + intervals (cpu)", st.rays.ms, st.validRays, 0);
        row("PairOF (cpu)", st.pairof.ms, st.pairof.samples, st.pairof.macs);
        row("SELF shading (cpu)", st.shading.ms, st.shading.samples, st.shading.macs);
        row("composite + normals (cpu)", st.composite.ms, 0, 0);
        row("PairOF + SELF (cpu)", st.pairof.ms + st.shading.ms, 0,
            st.pairof.macs + st.shading.macs);
        row("total (wall)", st.wallMs, 0, st.pairof.macs + st.shading.macs, true);
        m["stages"] = ms;
        if (mode == Sampling::Reference)
          refRgb = fr.rgb, refAlpha = fr.alpha;
        else if (refRgb.size() == fr.rgb.size()) {
          const double pr = psnr(fr.rgb, refRgb), pa = psnr(fr.alpha, refAlpha);
          m["psnr_vs_reference"] = {{"rgb", pr}, {"alpha", pa}};
          if (!json)
            std::printf("  fast vs reference: rgb PSNR %.2f dB, alpha PSNR %.2f dB\n", pr, pa);
        }
        run[mname] = m;
      }
      out["runs"].push_back(run);
    };
    arena.execute(body);
  }
  out["peak_rss_mb"] = peakRssMb();
  if (json)
    std::printf("%s\n", out.dump(2).c_str());
  else
    std::printf("\npeak RSS %.0f MB\n", peakRssMb());
  return 0;
}

class BenchCommand final : public Command {
 public:
  void add(CLI::App& app) override {
    bench_ = app.add_subcommand(
        "bench", "time one neural frame per stage (reference and fast sampling), 1 and 2 threads");
    bench_
        ->add_option("--avatar", ba_.avatar,
                     "avatar (*.avatar.safetensors, a reference latest.tar or a shipped avatar's "
                     "name); default: the committed default avatar")
        ->default_str(hvr::defaultAsset(hvr::kDefaultAvatarRel));
    bench_->add_option("--pose", ba_.pose, "pose JSON; default: the README demo pose")
        ->default_str(hvr::defaultAsset(hvr::kDefaultPoseRel));
    bench_->add_flag("--json", json_, "print one JSON document (for scripts) instead of the table");
    bench_->add_option("--camera", ba_.camera, "camera JSON");
    bench_->add_option("--reference-input", ba_.referenceInput,
                       "network-level inputs (conformance input.json format)");
    bench_->add_option("--size", ba_.size, "image side when framing automatically")
        ->check(CLI::Range(8, hvr::kMaxImageSide));
    bench_->add_option("--samples", ba_.fastSamples, "fast-mode samples per ray")
        ->check(CLI::Range(2, 1024));
    addFastSamplingOptions(bench_, &ba_);
    bench_->add_option("--precision", ba_.precision, "fast-mode GEMM precision: f32, bf16 or auto");
    bench_->add_option("--threads-list", threadList_, "comma-separated thread counts");
    bench_->add_option("--seed", ba_.seed, "part sample seed");
    bench_
        ->add_option("--sampling", sampling_,
                     "which sampling modes to time: both, fast or reference (fast-vs-reference "
                     "PSNR needs both)")
        ->check(CLI::IsMember({"both", "fast", "reference"}));
    bench_
        ->add_option(
            "--repeat", repeat_,
            "render each timed frame this many times; report the median and minimum wall time")
        ->check(CLI::Range(1, 1000));
  }
  std::optional<int> run() override {
    if (!*bench_) return std::nullopt;
    return runBench(ba_, threadList_, json_, sampling_, repeat_);
  }

 private:
  CLI::App* bench_ = nullptr;
  RenderArgs ba_;
  std::string threadList_ = "1,2", sampling_ = "both";
  bool json_ = false;
  int repeat_ = 1;
};

}  // namespace

std::unique_ptr<Command> makeBenchCommand() { return std::make_unique<BenchCommand>(); }

}  // namespace hvr::client
