// hvr: the command-line tool (local renders, import, info, bench).
#include <CLI/CLI.hpp>
#include <tbb/global_control.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <limits>
#include <optional>
#include <nlohmann/json.hpp>
#include <sstream>
#include <sys/resource.h>
#include <unistd.h>
#include <tbb/parallel_for.h>
#include <tbb/partitioner.h>
#include <tbb/task_arena.h>

#include "client/progress.h"
#include "client/remote.h"
#include "client/train_data.h"
#include "proto/request.h"
#include "core/avatar.h"
#include "core/mesh_export.h"
#include "core/default_assets.h"
#include "core/camera.h"
#include "core/frame_state.h"
#include "core/neural_render.h"
#include "core/error.h"
#include "core/gltf_import.h"
#include "core/hand_model.h"
#include "core/image_io.h"
#include "core/mano_hd.h"
#include "core/mano_import.h"
#include "core/mesh_render.h"
#include "core/metrics.h"
#include "core/official_import.h"
#include "core/pose.h"
#include "core/timing.h"
#include "core/version.h"
#include "core/proxy_shell.h"
#include "core/safetensors.h"
#include "core/torch_checkpoint.h"
#include "core/zip_reader.h"

namespace {

bool parseSamplingOk(const std::string& s) { return s == "reference" || s == "fast"; }

using Clock = std::chrono::steady_clock;
using hvr::msSince;

struct RenderArgs {
  std::string mode, hand, avatar, pose, camera, out = "out/frame.exr", png, compression = "zip";
  int size = 256, threads = 0, hdLevels = 2;
  uint64_t seed = 0;
  // neural
  std::string precision = "auto";
  std::string sampling = "fast", referenceInput, albedoShift, albedoTarget, shadowBones;
  int fastSamples = 64;
  int interpStride = 0;  // 0 = the avatar's calibrated stride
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

hvr::client::RemoteRender toRemote(const RenderArgs& a) {
  hvr::client::RemoteRender r;
  r.server = a.server;
  r.avatar = a.avatar;
  r.pose = a.pose;
  r.framing = a.framing;
  r.camera = a.camera;
  r.out = a.out;
  r.sampling = a.sampling;
  r.precision = a.precision;
  r.appearance = a.appearance;
  r.encoding = a.encoding;
  r.size = a.size;
  r.samples = a.fastSamples == 64 ? 0 : a.fastSamples;
  r.distance = a.distance;
  r.lightScale = a.lightScale;
  r.seed = a.seed;
  r.albedoShift = a.albedoShift;
  r.albedoTarget = a.albedoTarget;
  r.shadowBones = a.shadowBones;
  r.albedoClamp = a.albedoClamp;
  r.boneOccupancy = a.boneOccupancy;
  r.half = a.half;
  r.layers = a.layers;
  r.deadline = a.deadline;
  r.pngPreviews = a.pngPreviews;
  return r;
}

using hvr::client::ensureParent;

// The EXR (atomic) and the optional PNG preview of a local render.
void writeOutputs(const RenderArgs& a, const hvr::Image& img) {
  hvr::ExrCompression comp;
  if (!hvr::parseCompression(a.compression, &comp)) hvr::fail("--compression is '", a.compression, "', expected none, zip, piz or dwaa");
  ensureParent(a.out);
  hvr::writeExr(a.out, img, comp);
  if (!a.png.empty()) {
    ensureParent(a.png);
    hvr::writePng(a.png, img);
  }
}

int runMeshRender(const RenderArgs& a) {
  using namespace hvr;
  auto t0 = Clock::now();
  HandPose pose = a.pose.empty() ? HandPose{} : HandPose::load(a.pose);
  if (pose.hand.empty() && pose.pca.empty()) pose.hand.assign(45, 0.f);
  // Without --hand the shipped default hand of the pose's side.
  HandModel base = HandModel::load(!a.hand.empty() ? a.hand : defaultAsset(pose.side == Side::Left ? kDefaultLeftHandRel : kDefaultHandRel));
  HandModel hd = a.hdLevels > 0 ? buildManoHD(base, a.hdLevels) : base;
  bool mirror = false;
  MatX3i faces;
  MatX3f verts = posedHandMesh(hd, pose, &faces, &mirror);
  std::vector<uint8_t> bones = argmaxBones(hd.weights);
  bones.resize(size_t(verts.rows()), 0);  // the seal vertex belongs to the wrist
  Camera cam = a.camera.empty() ? Camera::lookAtPoints(verts, a.size) : Camera::load(a.camera);
  double tPose = msSince(t0);
  auto t1 = Clock::now();
  MeshRenderOptions opt;
  opt.seed = a.seed;
  Image img = renderMesh(verts, faces, bones, cam, opt);
  img.attributes["mode"] = "mesh";
  img.attributes["colour"] = kLinearRec709;  // (the preview's shaded bone colours, as EXR and PNG conventions read them)
  img.attributes["hand"] = hd.name;
  img.attributes["side"] = sideName(pose.side);
  if (mirror) img.attributes["mirrored"] = std::string("posed mirrored (the hand model is a ") + sideName(hd.side) + " hand)";
  img.attributes["camera"] = cam.toJson();
  double tRender = msSince(t1);
  writeOutputs(a, img);
  size_t covered = 0;
  for (float v : img.find("A")->data) covered += v > 0;
  std::printf("hvr render: mesh %s (%d vertices, %d faces) %dx%d -> %s%s%s; %zu hand pixels; pose %.1f ms, trace+shade %.1f ms\n",
              hd.name.c_str(), int(verts.rows()), int(faces.rows()), cam.width, cam.height, a.out.c_str(),
              a.png.empty() ? "" : ", ", a.png.c_str(), covered, tPose, tRender);
  return 0;
}

int runTorchInfo(const std::string& path) {
  using namespace hvr;
  PyRef root = loadTorchCheckpoint(path);
  std::printf("%s: PyTorch zip checkpoint, top level %s\n", path.c_str(), root->kindName());
  auto show = [](const PyRef& d, const std::string& indent) {
    size_t nt = 0;
    int64_t elems = 0;
    for (size_t i = 0; i + 1 < d->items.size(); i += 2) {
      const PyRef& k = d->items[i];
      const PyRef& v = d->items[i + 1];
      std::string key = k->kind == PyObj::Str ? k->s : std::string("<") + k->kindName() + ">";
      if (v->kind == PyObj::TensorK) {
        ++nt;
        elems += v->tensor->numel();
        std::printf("%s%-60s %-5s %s\n", indent.c_str(), key.c_str(), dtypeName(v->tensor->dtype), shapeStr(v->tensor->shape).c_str());
      } else if (v->kind == PyObj::Int) {
        std::printf("%s%-60s int %lld\n", indent.c_str(), key.c_str(), (long long)v->i);
      } else {
        std::printf("%s%-60s %s (%zu items)\n", indent.c_str(), key.c_str(), v->kindName(), v->items.size());
      }
    }
    if (nt) std::printf("%s%zu tensors, %lld elements\n", indent.c_str(), nt, (long long)elems);
  };
  if (root->kind == PyObj::TensorK) {
    std::printf("  bare tensor %s %s\n", dtypeName(root->tensor->dtype), shapeStr(root->tensor->shape).c_str());
    return 0;
  }
  if (root->kind != PyObj::Dict) return 0;
  show(root, "  ");
  for (const char* sub : {"network", "state_dict"})
    if (PyRef d = root->get(sub); d && d->kind == PyObj::Dict) {
      std::printf("  %s:\n", sub);
      show(d, "    ");
    }
  return 0;
}


hvr::Vec3f parseRgb(const std::string& s, const char* flag) {
  auto v = hvr::client::parseFloatList(s, flag, 3);
  return {v[0], v[1], v[2]};
}

// The request of a neural render from the CLI flags: the pose and camera JSON become the hvr.v1 request
// `hvr render --server` sends, resolved by the server's own path (proto/request.h), so a local render is
// the server's render by construction; then the local-only A/B knobs. --reference-input (the original
// code's input.json, already in its network units) replaces the frame; the options resolve as always.
hvr::api::ResolvedFrame resolveNeural(const RenderArgs& a, const hvr::Avatar& av) {
  using namespace hvr;
  if (!parseSamplingOk(a.sampling)) fail("--sampling is '", a.sampling, "', expected reference or fast");
  hvr::client::RemoteRender rr = toRemote(a);
  if (!a.referenceInput.empty()) rr.pose.clear(), rr.camera.clear();
  api::ResolvedFrame r = hvr::client::resolveLocal(rr, av);
  NeuralRenderParams& p = r.params;
  p.fastInterpStride = a.interpStride;
  p.fastPixelTolerance = a.pixelTolerance;
  p.fastBoneMargin = a.boneMargin < 0 ? -1.f : a.boneMargin / 100.f;  // mm -> dm
  if (a.referenceInput.empty()) return r;
  std::ifstream f(a.referenceInput);
  if (!f) fail("cannot open --reference-input '", a.referenceInput, "'");
  nlohmann::json j;
  try { j = nlohmann::json::parse(f); } catch (const std::exception& e) { fail(a.referenceInput, ": not valid JSON: ", e.what()); }
  auto vec = [&](const char* k, size_t n) {
    if (!j.contains(k) || !j[k].is_array() || j[k].size() != n) fail(a.referenceInput, ": field '", k, "' must be an array of ", n, " numbers");
    return j[k].get<std::vector<float>>();
  };
  auto pv = vec("dst_posevec_float32", 45);
  for (int i = 0; i < 45; ++i) r.input.pose45[i] = pv[size_t(i)];
  r.input.poseHasOffset = true;
  auto root = vec("root_rotation_axis_angle_cam", 3);
  r.input.root = Vec3f(root[0], root[1], root[2]);
  r.side = av.cfg.side;
  r.autoFrame = false;
  r.thIsTransl = false;  // Th places the network origin (the reference's own units)
  p.translOrigin = TranslOrigin::MiddleMcp;
  auto th = vec("Th", 3);
  p.Th = Vec3f(th[0], th[1], th[2]);
  p.cam = NeuralCamera{};
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k) p.cam.K(i, k) = j.at("K").at(size_t(i)).at(size_t(k)).get<float>();
  if (j.contains("R"))
    for (int i = 0; i < 3; ++i)
      for (int k = 0; k < 3; ++k) p.cam.R(i, k) = j["R"][size_t(i)][size_t(k)].get<float>();
  if (j.contains("T")) { auto T = vec("T", 3); p.cam.T = Vec3f(T[0], T[1], T[2]); }
  p.cam.width = j.value("image_width", 256);
  p.cam.height = j.value("image_height", 256);
  auto bmin = vec("ray_box_min", 3), bmax = vec("ray_box_max", 3);
  p.rayBox = std::make_pair(Vec3f(bmin[0], bmin[1], bmin[2]), Vec3f(bmax[0], bmax[1], bmax[2]));
  if (j.contains("bgcolor_0_255")) { auto bg = vec("bgcolor_0_255", 3); p.background = Vec3f(bg[0], bg[1], bg[2]) / 255.f; }
  return r;
}

int runNeuralRender(const RenderArgs& a) {
  using namespace hvr;
  if (a.avatar.empty()) fail("--mode neural needs --avatar (an *.avatar.safetensors or a reference latest.tar)");
  auto t0 = Clock::now();
  Avatar av = Avatar::load(a.avatar);
  const double tLoad = msSince(t0);
  api::ResolvedFrame req = resolveNeural(a, av);
  t0 = Clock::now();
  const auto fs = api::frameStateFor(av, req, nullptr);  // (the other hand: built mirrored, flipped back at the end)
  const double tFrame = msSince(t0);
  api::placeCamera(av, *fs, &req);
  // A bar per tile on a terminal (a long render shows it is alive); nothing in logs for one frame.
  std::optional<hvr::client::Progress> bar;
  if (isatty(STDERR_FILENO) == 1)
    req.params.progress = [&](int done, int total) {
      if (!bar) bar.emplace("hvr render: tiles", size_t(total));
      bar->update(size_t(done));
    };
  NeuralFrame fr = api::renderPlaced(av, *fs, req);
  bar.reset();
  Image& img = fr.image;
  writeOutputs(a, img);
  const auto& st = fr.stats;
  std::printf("hvr render: neural %s %dx%d sampling %s -> %s%s%s\n  load %.0f ms, frame state %.0f ms, render %.0f ms wall (%s%s); "
              "%lld valid rays (%lld interpolated, %lld shaded at their neighbours' geometry), %lld samples (%lld in a bone box), %lld pair evaluations, %lld shaded\n",
              av.cfg.name.c_str(), req.params.cam.width, req.params.cam.height, a.sampling.c_str(), a.out.c_str(), a.png.empty() ? "" : ", ",
              a.png.c_str(), tLoad, tFrame, st.wallMs, st.gemm.c_str(),
              req.params.sampling == Sampling::Fast ? (av.cfg.shell.valid ? ", calibrated shell" : ", bone-box intervals: run hvr calibrate") : "",
              (long long)st.validRays, (long long)st.interpolatedPixels, (long long)st.geometryShadedPixels, (long long)st.samples, (long long)st.inBox,
              (long long)st.pairEvals, (long long)st.shaded);
  return 0;
}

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

int runBench(RenderArgs a, const std::string& threadList, bool json, const std::string& sampling, int repeat) {
  using namespace hvr;
  if (a.avatar.empty()) a.avatar = hvr::defaultAsset(hvr::kDefaultAvatarRel);
  if (a.pose.empty() && a.referenceInput.empty()) a.pose = hvr::defaultAsset(hvr::kDefaultPoseRel);
  Avatar av = Avatar::load(a.avatar);
  const std::vector<int> threads = hvr::client::parseIntList(threadList, "--threads-list", 1, 256);
  // What the GEMMs can do here: the best of the network's layer shapes (batch 512), per precision, with
  // every thread of the arena running its own GEMM as the renderer does.
  auto peak = [&](kern::Precision prec, int nt) {
    std::vector<double> rate(size_t(nt), 0.0);
    double best = 0;
    // The better of oneDNN and (bf16 on AVX512-BF16) hvr's own kernel: efficiency is stated against the
    // fastest GEMM this machine ran, not against the library the render happened to use.
    for (kern::GemmBackend be : {kern::GemmBackend::Dnnl, kern::GemmBackend::Hvr}) {
      if (be == kern::GemmBackend::Hvr && kern::bestBackend(prec) != kern::GemmBackend::Hvr) continue;
      for (auto [K, N] : {std::pair{128, 128}, {256, 256}}) {
        tbb::parallel_for(0, nt, [&](int i) { rate[size_t(i)] = kern::measureGemmGflops({be, prec}, 512, K, N); }, tbb::static_partitioner());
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
    std::printf("hvr bench: avatar %s (%d vertices), %s\n  CPU %s; GEMMs: %s\n", av.cfg.name.c_str(), av.numVertices(),
                a.referenceInput.empty() ? a.pose.c_str() : a.referenceInput.c_str(), out["cpu"].get<std::string>().c_str(),
                (kern::describe({kern::bestBackend(kern::Precision::F32), kern::Precision::F32}) + ", " +
                 kern::describe({kern::bestBackend(kern::Precision::BF16), kern::Precision::BF16}))
                    .c_str());
  for (int nt : threads) {
    tbb::task_arena arena(nt);
    auto body = [&] {
      nlohmann::json run;
      run["threads"] = nt;
      const double pf32 = peak(kern::Precision::F32, nt), pbf16 = kern::nativeBf16() ? peak(kern::Precision::BF16, nt) : 0.0;
      run["gemm_peak_gflops"] = {{"f32", pf32}, {"bf16", pbf16}};
      api::ResolvedFrame req = resolveNeural(a, av);
      auto t0 = Clock::now();
      FrameState fs = buildFrame(av, HandSide(av, req.input, req.side).stateInput());  // (the other hand: timed in its mirrored world)
      const double tFrame = msSince(t0);
      api::placeCamera(av, fs, &req);
      const auto& ft = fs.timings;
      run["width"] = req.params.cam.width;
      run["height"] = req.params.cam.height;
      run["frame_state_ms"] = tFrame;
      if (!json) {
        std::printf("\n[%d thread%s] %dx%d; measured GEMM peak (best of oneDNN and hvr's kernel, batch 512, one GEMM per thread): f32 %.0f GFLOP/s, bf16 %s\n", nt,
                    nt > 1 ? "s" : "", req.params.cam.width, req.params.cam.height, pf32,
                    pbf16 > 0 ? (std::to_string(int(pbf16 + 0.5)) + " GFLOP/s").c_str() : "n/a (no native bf16)");
        std::printf("  %-26s %10s %10s %9s %10s %9s %7s\n", "stage", "ms", "samples", "per ray", "GMAC", "GFLOP/s", "% peak");
      }
      double peakNow = pf32;
      int64_t raysNow = 0;
      nlohmann::json* stages = nullptr;
      auto row = [&](const char* name, double ms, long long samples, double macs, bool wall = false) {
        const double gf = ms > 0 ? 2.0 * macs / (ms * 1e6) : 0.0;
        // CPU milliseconds are summed over threads: per-thread rate against the per-thread peak.
        const double frac = macs > 0 && peakNow > 0 ? gf / (wall ? peakNow : peakNow / nt) : 0.0;
        const double perRay = raysNow > 0 && samples > 0 ? double(samples) / double(raysNow) : 0.0;
        if (!json) {
          std::printf("  %-26s %10.1f %10lld %9s %10.3f %9.1f %7s\n", name, ms, samples, perRay > 0 ? std::to_string(perRay).substr(0, 5).c_str() : "",
                      macs * 1e-9, gf, frac > 0 ? (std::to_string(int(100 * frac + 0.5)) + " %").c_str() : "");
        }
        if (stages) (*stages)[name] = {{"ms", ms}, {"samples", samples}, {"samples_per_ray", perRay}, {"gmac", macs * 1e-9}, {"gflops", gf}, {"peak_fraction", frac}};
      };
      nlohmann::json frameStages;
      stages = &frameStages;
      row("frame: M_shape (wall)", ft.deformMs, av.numVertices(), ft.deformMacs, true);
      row("frame: LBS + boxes (wall)", ft.lbsMs, av.numVertices(), 0, true);
      row("frame: Q_part codes (wall)", ft.encodeMs, 16LL * (av.cfg.nTight + av.cfg.nExtended), ft.encodeMacs, true);
      row("frame: anchors + k-NN (wall)", ft.anchorsMs, (long long)fs.anchors.rows(), 0, true);
      run["frame_stages"] = frameStages;
      if (!json) std::printf("  frame state wall %.1f ms\n", tFrame);
      std::vector<float> refRgb, refAlpha;
      std::vector<Sampling> modes;
      if (sampling != "fast") modes.push_back(Sampling::Reference);
      if (sampling != "reference") modes.push_back(Sampling::Fast);
      for (Sampling mode : modes) {
        NeuralRenderParams p = req.params;
        p.sampling = mode;
        // --repeat: the same frame N times (same bytes each time); the table shows the last run's stages and
        // the wall time's median and minimum over the runs.
        std::vector<double> walls;
        NeuralFrame fr;
        for (int r = 0; r < repeat; ++r) {
          auto fresh = std::make_shared<FrameScenes>();  // as for a new pose: the Embree scenes are made again
          fresh->pool = fs.scenes->pool;                 // (refitted from the avatar's pool, as a new pose's are)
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
          std::printf("  -- %s sampling (%s): wall %.1f ms, %lld valid rays (%lld interpolated, %lld shaded at their neighbours' geometry), %lld samples, %lld pair evals, %lld shaded\n", mname,
                      st.gemm.c_str(), st.wallMs, (long long)st.validRays, (long long)st.interpolatedPixels, (long long)st.geometryShadedPixels, (long long)st.samples, (long long)st.pairEvals,
                      (long long)st.shaded);
        if (!json && repeat > 1) std::printf("  %d runs: wall median %.1f ms, min %.1f ms\n", repeat, wallMedian, wallMin);
        if (!json)
          std::printf("  wall: setup %.1f, first pass %.1f, proxy trace %.1f, finer passes %.1f, film %.1f ms\n", st.setupMs, st.firstPassMs, st.proxyMs,
                      st.finerPassesMs, st.filmMs);
        nlohmann::json m{{"gemm", st.gemm}, {"wall_ms", st.wallMs}, {"runs", repeat}, {"wall_ms_median", wallMedian}, {"wall_ms_min", wallMin}, {"valid_rays", st.validRays}, {"interpolated_pixels", st.interpolatedPixels}, {"geometry_shaded_pixels", st.geometryShadedPixels}, {"samples", st.samples},
                         {"pair_evals", st.pairEvals}, {"shaded", st.shaded},
                         {"wall_phases_ms", {{"setup", st.setupMs}, {"first_pass", st.firstPassMs}, {"proxy_trace", st.proxyMs}, {"finer_passes", st.finerPassesMs}, {"film", st.filmMs}}}};
        nlohmann::json ms;
        stages = &ms;
        row("rays + intervals (cpu)", st.rays.ms, st.validRays, 0);
        row("PairOF (cpu)", st.pairof.ms, st.pairof.samples, st.pairof.macs);
        row("SELF shading (cpu)", st.shading.ms, st.shading.samples, st.shading.macs);
        row("composite + normals (cpu)", st.composite.ms, 0, 0);
        row("PairOF + SELF (cpu)", st.pairof.ms + st.shading.ms, 0, st.pairof.macs + st.shading.macs);
        row("total (wall)", st.wallMs, 0, st.pairof.macs + st.shading.macs, true);
        m["stages"] = ms;
        if (mode == Sampling::Reference) refRgb = fr.rgb, refAlpha = fr.alpha;
        else if (refRgb.size() == fr.rgb.size()) {
          const double pr = psnr(fr.rgb, refRgb), pa = psnr(fr.alpha, refAlpha);
          m["psnr_vs_reference"] = {{"rgb", pr}, {"alpha", pa}};
          if (!json) std::printf("  fast vs reference: rgb PSNR %.2f dB, alpha PSNR %.2f dB\n", pr, pa);
        }
        run[mname] = m;
      }
      out["runs"].push_back(run);
    };
    arena.execute(body);
  }
  out["peak_rss_mb"] = peakRssMb();
  if (json) std::printf("%s\n", out.dump(2).c_str());
  else std::printf("\npeak RSS %.0f MB\n", peakRssMb());
  return 0;
}

struct MeshArgs {
  std::string avatar, pose, out, server;
  double deadline = 300;
  int resolution = 128;
  float level = 0.5f;
  bool noColour = false;
  uint64_t seed = 0;
};

// hvr mesh: the posed avatar's occupancy surface as a mesh (docs/rendering.md, "Mesh export").
int runMesh(const MeshArgs& m) {
  using namespace hvr;
  auto t0 = Clock::now();
  meshFormatOf(m.out);  // the output's format before any work
  Avatar av = Avatar::load(m.avatar.empty() ? defaultAsset(kDefaultAvatarRel) : m.avatar);
  RenderArgs ra;
  ra.pose = m.pose.empty() ? defaultAsset(kDefaultPoseRel) : m.pose;
  ra.seed = m.seed;
  const api::ResolvedFrame req = resolveNeural(ra, av);
  const HandSide hs(av, req.input, req.side);
  const bool mirror = hs.mirror;
  const FrameState fs = buildFrame(av, hs.stateInput());
  MeshExportOptions opt;
  opt.resolution = m.resolution;
  opt.level = m.level;
  opt.colour = !m.noColour;
  ExtractedMesh mesh = avatarMesh(av, fs, opt);
  // The posed proxy (the sealed MANO-HD mesh) in the same frame, for the distance report.
  MatX3f proxy = fs.posed / av.cfg.scale;
  if (mirror) {  // the other hand: the mirrored world's mesh, mirrored back
    mirrorMesh(&mesh);
    proxy.col(0) *= -1.f;
  }
  const HandPose pose = HandPose::load(ra.pose);
  const Vec3f transl = hs.meshTranslation(fs, pose.transl, pose.translOrigin);  // the network frame's origin in the world (metres)
  mesh.V.rowwise() += transl.transpose();
  proxy.rowwise() += transl.transpose();
  std::vector<float> d = distancesToMesh(mesh, proxy, fs.sealedFaces);
  double mean = 0;
  for (float v : d) mean += v / double(std::max<size_t>(1, d.size()));
  std::vector<float> sorted = d;
  std::sort(sorted.begin(), sorted.end());
  const float p95 = sorted.empty() ? 0.f : sorted[std::min(sorted.size() - 1, size_t(0.95 * double(sorted.size())))];
  ensureParent(m.out);
  writeMesh(mesh, m.out);
  std::printf("hvr mesh: %s%s -> %s\n  grid %dx%dx%d (voxel %.2f mm, %lld occupancy evaluations), level %g: %lld vertices, %lld triangles, %s\n"
              "  distance to the posed MANO-HD proxy: mean %.2f mm, 95th percentile %.2f mm, max %.2f mm\n"
              "  occupancy %.0f ms, extraction %.0f ms, colour %.0f ms, total %.0f ms\n",
              av.cfg.name.c_str(), mirror ? " (the other hand: mirrored)" : "", m.out.c_str(), mesh.grid[0], mesh.grid[1], mesh.grid[2], 1e3 * mesh.voxel,
              (long long)mesh.evaluated, double(m.level), (long long)mesh.V.rows(), (long long)mesh.F.rows(),
              isClosedManifold(mesh) ? "closed" : "NOT closed", 1e3 * mean, 1e3 * p95, sorted.empty() ? 0.0 : 1e3 * sorted.back(), mesh.fieldMs,
              mesh.extractMs, mesh.colourMs, msSince(t0));
  return 0;
}

struct CalibrateArgs {
  std::string avatar, out;
  int poses = 24, probes = 3000;
  uint64_t seed = 1;
};

int runCalibrate(const CalibrateArgs& c) {
  using namespace hvr;
  const bool isSafetensors = c.avatar.size() > 12 && c.avatar.substr(c.avatar.size() - 12) == ".safetensors";
  const std::string out = c.out.empty() ? c.avatar : c.out;
  if (!isSafetensors && c.out.empty())
    fail("hvr calibrate: ", c.avatar, " is not an *.avatar.safetensors; give -o NAME.avatar.safetensors for the calibrated copy");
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
    m.how += "; " + ic.how;
    av.setShell(m);
  }
  ensureParent(out);
  av.save(out);
  static const char* names[17] = {"wrist/palm", "index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1", "pinky2",
                                  "pinky3",     "ring1",  "ring2",  "ring3",  "thumb1",  "thumb2",  "thumb3",  "wrist cap"};
  std::printf("hvr calibrate: %s -> %s (%.1f s)\n  shell outside the proxy, largest per region (mm):", c.avatar.c_str(), out.c_str(), msSince(t0) / 1000);
  for (int r = 0; r < 17; ++r) std::printf("%s %s %.1f", r ? "," : "", names[r], 100.f * m.outside[size_t(r)]);
  std::printf("\n  inside depth to transmittance < 1e-4: %.0f mm (reached at %.0f %% of the probes)\n  dense-phase interpolation stride %d\n"
              "  image-space pixel tolerance %g%s\n  bone margin %g mm%s\n  %s\n",
              100.f * m.inside, 100.f * m.opaqueFraction, m.interpStride, m.pixelTolerance, m.pixelTolerance > 0 ? "" : " (off)", 100.f * m.boneMargin,
              m.boneMargin > 0 ? "" : " (off)", m.how.c_str());
  return 0;
}

int runInfo(const std::string& path) {
  using namespace hvr;
  {
    auto head = readFileBytes(path, size_t(16) << 30);
    if (looksLikeZip(head.data(), head.size()) || (head.size() > 1 && head[0] == 0x80)) return runTorchInfo(path);
    auto starts = [&](std::initializer_list<uint8_t> magic) {
      return head.size() >= magic.size() && std::equal(magic.begin(), magic.end(), head.begin());
    };
    if (starts({0x76, 0x2f, 0x31, 0x01})) {  // OpenEXR: the images hvr render / hvr-server / hvr batch write
      const Image img = readExr(path);
      std::printf("%s: OpenEXR image %dx%d, %zu channels:", path.c_str(), img.width, img.height, img.channels.size());
      for (auto& c : img.channels) std::printf(" %s", c.name.c_str());
      std::printf("\n");
      for (auto& [k, v] : img.attributes) std::printf("  hvr/%-12s %s\n", k.c_str(), v.size() > 160 ? (v.substr(0, 157) + "...").c_str() : v.c_str());
      if (img.hasCamera) std::printf("  worldToCamera and worldToNDC present\n");
      return 0;
    }
    if (starts({0x89, 'P', 'N', 'G'}) || starts({0xff, 0xd8, 0xff})) {
      const Image8 img = readImage8(path);
      std::printf("%s: %s image %dx%d, %d channels (8 bits)\n", path.c_str(), head[0] == 0x89 ? "PNG" : "JPEG", img.width, img.height, img.channels);
      return 0;
    }
    // safetensors: an 8-byte little-endian header length, then a JSON header starting with '{'.
    if (head.size() < 9 || head[8] != '{') {
      std::string what = head.empty() ? "an empty file" : head[0] == '{' || head[0] == '[' ? "JSON text (a pose, camera or job file?)" : "not a format hvr knows";
      fail(path, ": not a safetensors asset, EXR, PNG, JPEG or PyTorch checkpoint (", what,
           "); hvr info reads *.avatar.safetensors, *.hand.safetensors, EXR/PNG outputs and latest.tar");
    }
  }
  TensorFile f = readSafetensors(path);
  std::string fmt = f.meta("format", "?");
  std::printf("%s: safetensors, format %s, %zu tensors\n", path.c_str(), fmt.c_str(), f.tensors.size());
  if (f.digestVerified) std::printf("  integrity: %s verified\n", f.meta(kDigestKey).c_str());
  else std::printf("  integrity: WARNING: no %s digest (written by another tool or an older hvr), so corruption cannot be detected; "
                   "writing it again with hvr adds one\n", kDigestKey);
  for (auto& [k, v] : f.metadata)
    if (k != "format") std::printf("  meta %-22s %s\n", k.c_str(), v.size() > 120 ? (v.substr(0, 117) + "...").c_str() : v.c_str());
  for (auto& [k, t] : f.tensors) std::printf("  %-56s %-5s %s\n", k.c_str(), dtypeName(t.dtype), shapeStr(t.shape).c_str());
  if (fmt.rfind("hvr.avatar", 0) == 0) {
    Avatar a = Avatar::fromTensorFile(f, path);
    std::printf("  check: avatar valid (%d MANO-HD vertices, %zu anchors, shadow input %d, side %s, sigma %g, soft_beta %g, %d ray samples)\n",
                a.numVertices(), a.anchorFaces.size(), a.self.shadow[0].in(), sideName(a.cfg.side), a.cfg.sigma, a.cfg.softBeta,
                a.cfg.nRaySamples);
    if (a.cfg.shell.valid) {
      float lo = 1e9f, hi = 0;
      for (float v : a.cfg.shell.outside) lo = std::min(lo, v), hi = std::max(hi, v);
      std::printf("  fast sampling: calibrated proxy shell, %.1f-%.1f mm outside (wrist cap %.1f mm), inside depth %.0f mm, interpolation stride %d%s, "
                  "pixel tolerance %g%s, bone margin %g mm%s\n",
                  100 * lo, 100 * hi, 100 * a.cfg.shell.outside[16], 100 * a.cfg.shell.inside, a.cfg.shell.interpStride,
                  a.cfg.shell.interpStride > 1 ? "" : " (off)", a.cfg.shell.pixelTolerance, a.cfg.shell.pixelTolerance > 0 ? "" : " (off)",
                  100 * a.cfg.shell.boneMargin, a.cfg.shell.boneMargin > 0 ? "" : " (off)");
    } else {
      std::printf("  fast sampling: no shell margins (run hvr calibrate); falls back to bone-box intervals\n");
    }
  }
  if (fmt.rfind("hvr.hand", 0) == 0) {
    HandModel m = HandModel::fromTensorFile(f, path);
    std::printf("  check: hand model valid (%d vertices, %d faces, %d betas, side %s, %zu-vertex wrist loop)\n",
                m.numVertices(), int(m.faces.rows()), m.numBetas(), sideName(m.side), m.seal_loop.size());
  }
  return 0;
}

// Neural unless --mode mesh or a --hand asks for the mesh preview.
bool isNeural(const RenderArgs& ra) { return ra.mode == "neural" || (ra.mode.empty() && ra.hand.empty()); }

constexpr const char* kSizeWithCamera = "--size applies to automatic framing only (the --camera JSON sets the image size and pose)";

// No flag of `hvr render` is silently ignored: each given flag applies to the render asked for, or the
// render is refused with the conflict named. The remote encoding follows --out's extension unless given.
void checkRenderFlags(const CLI::App& cmd, RenderArgs& ra) {
  auto given = [&](const char* f) { return cmd.count(f) > 0; };
  auto refuse = [&](const std::vector<const char*>& flags, const std::string& why) {
    for (const char* f : flags)
      if (given(f)) hvr::fail(f, " ", why);
  };
  const bool remote = !ra.server.empty();
  const bool neural = isNeural(ra);
  const std::vector<const char*> edits = {"--light-scale", "--albedo-shift", "--albedo-target", "--albedo-clamp", "--shadow-bones"};
  if (remote) {
    refuse({"--png", "--compression"}, "does not apply with --server (the server encodes: --encoding png|piz|zip|none|dwaa, or an --out ending in .png)");
    refuse({"--threads"}, "does not apply with --server (the server's threads render)");
    refuse({"--mode", "--hand", "--hd-levels"}, "does not apply with --server (servers render neural avatars)");
    refuse({"--reference-input", "--interp-stride", "--pixel-tolerance", "--bone-margin"}, "does not apply with --server (local renders only)");
    if (!ra.appearance.empty())
      refuse(edits, "conflicts with --appearance (the appearance holds the edit; give one or the other)");
    const bool png = ra.out.ends_with(".png");
    if (!given("--encoding")) ra.encoding = png ? "png" : "zip";
    else if ((ra.encoding == "png") != png)
      hvr::fail("--encoding ", ra.encoding, " conflicts with --out ", ra.out, " (", png ? "a .png name needs --encoding png" : "PNG bytes need an --out ending in .png", ")");
  } else {
    refuse({"--appearance", "--encoding", "--layers", "--half", "--deadline"}, "applies to remote renders only (give --server HOST:PORT)");
  }
  if (!ra.camera.empty()) {
    if (given("--size")) hvr::fail(kSizeWithCamera);
    refuse({"--distance"}, "applies to automatic framing only (the --camera JSON sets the image size and pose)");
  }
  if (!ra.referenceInput.empty()) refuse({"--pose", "--camera", "--size", "--distance"}, "conflicts with --reference-input (it holds the pose and the camera)");
  if (neural) {
    refuse({"--hd-levels"}, "applies to --mode mesh (an avatar carries its own MANO-HD mesh)");
  } else {
    refuse({"--sampling", "--samples", "--interp-stride", "--pixel-tolerance", "--bone-margin", "--precision", "--bone-occupancy", "--reference-input"}, "applies to --mode neural only");
    refuse(edits, "applies to --mode neural only");
  }
  if (ra.sampling != "fast") refuse({"--samples", "--interp-stride", "--pixel-tolerance", "--bone-margin"}, "applies to --sampling fast only");
}

// hvr avatars (local): the names hvr-server would serve from this folder, with what each file holds.
int listLocalAvatars(const std::string& dir) {
  std::vector<std::string> files;
  std::error_code ec;
  for (auto& e : std::filesystem::directory_iterator(dir, ec))
    if (!hvr::avatarNameFromPath(e.path().filename().string()).empty()) files.push_back(e.path().string());
  if (ec) hvr::fail("hvr avatars: cannot list ", dir, ": ", ec.message());
  std::sort(files.begin(), files.end());
  std::printf("%zu avatar(s) in %s (hvr-server --avatars %s serves them by these names)\n", files.size(), dir.c_str(), dir.c_str());
  for (auto& f : files) {
    try {
      const hvr::Avatar a = hvr::Avatar::load(f);
      std::printf("  %-24s %-5s %6d vertices  fast sampling: %s\n", a.cfg.name.c_str(), hvr::sideName(a.cfg.side), a.numVertices(),
                  a.cfg.shell.valid ? "calibrated shell" : "bone-box intervals (run hvr calibrate)");
    } catch (const std::exception& e) {
      std::printf("  %-24s refused: %s\n", hvr::avatarNameFromPath(f.substr(f.find_last_of('/') + 1)).c_str(), e.what());
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"hvr: CPU renderer for HandAvatar-style neural hand avatars"};
  app.set_version_flag("--version", "hvr " + hvr::versionString());
  app.option_defaults()->always_capture_default();  // --help shows every option's default
  app.require_subcommand(1);
  RenderArgs ra;
  auto* render = app.add_subcommand("render", "render one frame locally");
  render->add_option("--mode", ra.mode, "neural (default; the avatar) or mesh (MANO-HD preview; default when --hand is given)")
      ->check(CLI::IsMember({"mesh", "neural"}));
  render->add_option("--hand", ra.hand, "hand model (*.hand.safetensors) for --mode mesh; default: the shipped default hand of the pose's side");
  render->add_option("--avatar", ra.avatar, "avatar (*.avatar.safetensors or a reference latest.tar) for --mode neural; default: the shipped default avatar");
  render->add_option("--sampling", ra.sampling, "reference (the reference ray box, 64 uniform samples) or fast (calibrated proxy shell, coarse-then-refine)");
  render->add_option("--samples", ra.fastSamples, "samples per ray in fast mode")->check(CLI::Range(2, 1024));
  render->add_option("--interp-stride", ra.interpStride, "fast mode: dense-phase interpolation stride (0 = the avatar's calibrated one, 1 = off)")
      ->check(CLI::Range(0, 8));
  render->add_option("--pixel-tolerance", ra.pixelTolerance, "fast mode: image-space interpolation tolerance (-1 = the avatar's calibrated one, 0 = off)")
      ->check(CLI::Range(-1.f, 1.f));
  render->add_option("--bone-margin", ra.boneMargin, "fast mode: bone margin in mm (PairOF skips bones whose part is farther; -1 = the avatar's calibrated one, 0 = off)")
      ->check(CLI::Range(-1.f, 1000.f));
  render->add_option("--precision", ra.precision, "GEMM precision: f32, bf16 or auto (bf16 in fast mode where the CPU has it; reference is always f32)");
  render->add_option("--light-scale", ra.lightScale, "texture edit: illumination x s")->check(CLI::Range(0.f, 100.f));
  render->add_option("--albedo-shift", ra.albedoShift, "texture edit: RGB delta added to the albedo, e.g. 0.1,0,-0.05");
  render->add_option("--albedo-target", ra.albedoTarget, "texture edit: target foreground mean albedo, e.g. 0.6,0.45,0.4");
  render->add_flag("--albedo-clamp", ra.albedoClamp, "clamp the edited albedo to [0, 1]");
  render->add_option("--shadow-bones", ra.shadowBones, "texture edit: bones whose directed occupancy is set to 0, e.g. 13,14,15");
  render->add_flag("--bone-occupancy", ra.boneOccupancy, "add layers occ.b00..b15");
  render->add_option("--reference-input", ra.referenceInput, "network-level inputs in the conformance input.json format");
  render->add_option("--server", ra.server, "render on hvr-server HOST:PORT (--avatar is then the server's avatar name)");
  render->add_option("--appearance", ra.appearance, "server appearance id (instead of inline edit flags)");
  render->add_option("--encoding", ra.encoding, "remote output: zip, piz, none, dwaa or png");
  render->add_option("--layers", ra.layers, "remote output layers: rgba albedo illum depth normal occupancy");
  render->add_flag("--half", ra.half, "remote output: half-float layers");
  render->add_option("--deadline", ra.deadline, "remote: seconds before the call is abandoned")->check(CLI::Range(0.1, 86400.0));
  render->add_option("--distance", ra.distance, "auto framing: hand distance from the camera in metres")->check(CLI::Range(0.05f, 100.f));
  render->add_option("--pose", ra.pose, "pose JSON (docs/formats.md); default: rest pose");
  render->add_option("--camera", ra.camera, "camera JSON; default: automatic square framing");
  render->add_option("--size", ra.size, "image side when framing automatically")->check(CLI::Range(8, hvr::kMaxImageSide));
  render->add_option("--hd-levels", ra.hdLevels, "MANO-HD subdivision levels")->check(CLI::Range(0, 3));
  render->add_option("--out", ra.out, "output EXR");
  render->add_option("--png", ra.png, "optional 8-bit PNG preview");
  render->add_option("--compression", ra.compression, "EXR compression: zip, piz, none, dwaa");
  render->add_option("--seed", ra.seed, "seed of the part surface samples (neural) or ambient-occlusion rays (mesh)");
  render->add_option("--threads", ra.threads, "worker threads (0 = all cores)");

  std::string gltfIn, gltfOut, gltfName, gltfLicense;
  auto* imp = app.add_subcommand("import", "convert assets into hvr formats");
  imp->require_subcommand(1);
  auto* impGltf = imp->add_subcommand("gltf", "skinned glTF/GLB hand (WebXR joint names) -> *.hand.safetensors");
  impGltf->add_option("input", gltfIn, "GLB or glTF file")->required()->check(CLI::ExistingFile);
  impGltf->add_option("-o,--out", gltfOut, "output hand model")->required();
  impGltf->add_option("--name", gltfName, "model name");
  impGltf->add_option("--license", gltfLicense, "licence notice stored in the metadata");

  RenderArgs ba;
  std::string threadList = "1,2";
  bool benchJson = false;
  std::string benchSampling = "both";
  int benchRepeat = 1;
  auto* bench = app.add_subcommand("bench", "time one neural frame per stage (reference and fast sampling), 1 and 2 threads");
  bench->add_option("--avatar", ba.avatar, "avatar (*.avatar.safetensors or a reference latest.tar); default: the committed default avatar")
      ->default_str(hvr::defaultAsset(hvr::kDefaultAvatarRel));
  bench->add_option("--pose", ba.pose, "pose JSON; default: the README demo pose")->default_str(hvr::defaultAsset(hvr::kDefaultPoseRel));
  bench->add_flag("--json", benchJson, "print one JSON document (for scripts) instead of the table");
  bench->add_option("--camera", ba.camera, "camera JSON");
  bench->add_option("--reference-input", ba.referenceInput, "network-level inputs (conformance input.json format)");
  bench->add_option("--size", ba.size, "image side when framing automatically")->check(CLI::Range(8, hvr::kMaxImageSide));
  bench->add_option("--samples", ba.fastSamples, "fast-mode samples per ray")->check(CLI::Range(2, 1024));
  bench->add_option("--interp-stride", ba.interpStride, "fast mode: dense-phase interpolation stride (0 = the avatar's calibrated one, 1 = off)")
      ->check(CLI::Range(0, 8));
  bench->add_option("--pixel-tolerance", ba.pixelTolerance, "fast mode: image-space interpolation tolerance (-1 = the avatar's calibrated one, 0 = off)")
      ->check(CLI::Range(-1.f, 1.f));
  bench->add_option("--bone-margin", ba.boneMargin, "fast mode: bone margin in mm (PairOF skips bones whose part is farther; -1 = the avatar's calibrated one, 0 = off)")
      ->check(CLI::Range(-1.f, 1000.f));
  bench->add_option("--precision", ba.precision, "fast-mode GEMM precision: f32, bf16 or auto");
  bench->add_option("--threads-list", threadList, "comma-separated thread counts");
  bench->add_option("--seed", ba.seed, "part sample seed");
  bench->add_option("--sampling", benchSampling, "which sampling modes to time: both, fast or reference (fast-vs-reference PSNR needs both)")
      ->check(CLI::IsMember({"both", "fast", "reference"}));
  bench->add_option("--repeat", benchRepeat, "render each timed frame this many times; report the median and minimum wall time")->check(CLI::Range(1, 1000));

  MeshArgs meshArgs;
  auto* meshCmd = app.add_subcommand("mesh", "the posed avatar's occupancy surface as a mesh (glTF binary, PLY or OBJ) with M_albedo vertex colours");
  meshCmd->add_option("--avatar", meshArgs.avatar, "avatar; default: the committed default avatar")->default_str(hvr::defaultAsset(hvr::kDefaultAvatarRel));
  meshCmd->add_option("--pose", meshArgs.pose, "pose JSON ('side': 'left' mirrors); default: the README demo pose")
      ->default_str(hvr::defaultAsset(hvr::kDefaultPoseRel));
  meshCmd->add_option("-o,--out", meshArgs.out, "output mesh: *.glb, *.ply or *.obj")->required();
  meshCmd->add_option("--resolution", meshArgs.resolution, "voxels along the longest axis of the bone boxes' bounds")->check(CLI::Range(8, 512))
      ->capture_default_str();
  meshCmd->add_option("--level", meshArgs.level, "occupancy iso-level")->check(CLI::Range(0.01f, 0.99f))->capture_default_str();
  meshCmd->add_flag("--no-colour", meshArgs.noColour, "no per-vertex M_albedo colours");
  meshCmd->add_option("--seed", meshArgs.seed, "part sample seed")->capture_default_str();
  meshCmd->add_option("--server", meshArgs.server, "HOST:PORT of hvr-server: ExportMesh there (--avatar is then a served name)");
  meshCmd->add_option("--deadline", meshArgs.deadline, "remote: seconds")->check(CLI::Range(1.0, 86400.0))->capture_default_str();

  std::string hdIn, hdOut;
  int hdLevels = 2;
  auto* hdCmd = app.add_subcommand("hd", "build the MANO-HD version of a hand model (subdivision, smoothing, wrist loop)");
  hdCmd->add_option("input", hdIn, "*.hand.safetensors")->required()->check(CLI::ExistingFile);
  hdCmd->add_option("-o,--out", hdOut, "output *.hand.safetensors")->required();
  hdCmd->add_option("--levels", hdLevels, "subdivision levels")->check(CLI::Range(0, 3));

  std::string offIn, offOut, offPairof, offLbs, offHand, offConfig;
  bool offCalibrate = false;
  std::vector<std::string> offSet;
  auto* impOff = imp->add_subcommand("official", "checkpoints of the original PyTorch code (latest.tar, pairof.ckpt, lbs_weights.pth)");
  impOff->add_option("input", offIn, "latest.tar (the trainer's checkpoint)");
  impOff->add_option("--pairof", offPairof, "pairof.ckpt (PairOF pre-training weights) -> *.pairof.safetensors");
  impOff->add_option("--lbs-weights", offLbs, "lbs_weights.pth (a bare (V,16) tensor) -> MANO-HD *.hand.safetensors; needs --hand");
  impOff->add_option("--hand", offHand, "base hand model for --lbs-weights");
  impOff->add_option("-o,--out", offOut, "output file")->required();
  impOff->add_option("--set", offSet, "metadata override KEY=VALUE (sigma, soft_beta, bbox_padding, scale, pose_offset, ...)");
  impOff->add_option("--config", offConfig, "JSON object of metadata overrides");
  impOff->add_flag("--calibrate", offCalibrate, "then run hvr calibrate on the imported avatar (fast sampling's shell margins)");

  std::string manoIn, manoOut, manoName, manoTips;
  bool manoHd = false;
  int manoSide = -1;
  auto* impMano = imp->add_subcommand("mano", "the user's own MANO_RIGHT.pkl / MANO_LEFT.pkl -> *.hand.safetensors");
  impMano->add_option("input", manoIn, "MANO pickle")->required()->check(CLI::ExistingFile);
  impMano->add_option("-o,--out", manoOut, "output hand model")->required();
  impMano->add_flag("--hd", manoHd, "write the MANO-HD (2 subdivisions) model");
  impMano->add_option("--name", manoName, "model name");
  impMano->add_option("--tips", manoTips, "fingertip vertex ids thumb,index,middle,ring,pinky (default 744,333,444,555,672)");
  impMano->add_option("--side", manoSide, "0 right, 1 left (default: from the file name)")->check(CLI::Range(0, 1));

  RenderArgs sa;
  std::string seqPoses, seqOut = "out/sequence";
  auto* seq = app.add_subcommand("sequence", "render a list of poses on hvr-server (RenderSequence)");
  seq->add_option("--server", sa.server, "HOST:PORT")->required();
  seq->add_option("--avatar", sa.avatar, "server avatar name (default: the server's only avatar)");
  seq->add_option("--poses", seqPoses, "JSON array of pose objects, or JSON lines")->required()->check(CLI::ExistingFile);
  seq->add_option("--camera", sa.camera, "camera JSON for every frame (default: automatic framing)");
  seq->add_option("--out-dir", seqOut, "output folder (frame_NNNNNN.exr)");
  seq->add_option("--sampling", sa.sampling, "reference or fast");
  seq->add_option("--precision", sa.precision, "GEMM precision: f32, bf16 or auto");
  seq->add_option("--size", sa.size, "automatic framing side");
  seq->add_option("--framing", sa.framing, "automatic framing: one camera for all poses (union), the first pose's (first), or each pose anew (each)")
      ->check(CLI::IsMember({"union", "first", "each"}))
      ->capture_default_str();
  seq->add_option("--seed", sa.seed, "part sample seed");
  seq->add_option("--encoding", sa.encoding, "zip, piz, none, dwaa or png");
  seq->add_option("--deadline", sa.deadline, "seconds");

  RenderArgs la;
  std::string liveOut = "out/live";
  double liveRate = 0;
  int livePreview = 2;  // progressive by default: what reaches an interactive rate on 2 cores
  auto* live = app.add_subcommand("live", "stream poses (JSON lines on stdin) to hvr-server (RenderLive); newest pose wins");
  live->add_option("--server", la.server, "HOST:PORT")->required();
  live->add_option("--avatar", la.avatar, "server avatar name (default: the server's only avatar)");
  live->add_option("--camera", la.camera, "camera JSON");
  live->add_option("--out-dir", liveOut, "output folder (pose_NNNNNN.exr)");
  live->add_option("--sampling", la.sampling, "reference or fast");
  live->add_option("--precision", la.precision, "GEMM precision: f32, bf16 or auto");
  live->add_option("--rate", liveRate, "send the stdin poses at this many per second (0 = as they come)")->check(CLI::Range(0.0, 1000.0));
  live->add_option("--preview", livePreview, "progressive: each new pose first at 1/N of the resolution, then full unless a newer pose came (0 or 1 = full frames only)")
      ->check(CLI::Range(0, 8));
  live->add_option("--size", la.size, "automatic framing side");
  live->add_option("--deadline", la.deadline, "seconds for the whole stream");

  RenderArgs aa;
  std::string appVerb, appId;
  auto* appc = app.add_subcommand("appearance", "texture edits stored on hvr-server: create | list | get | delete");
  appc->add_option("verb", appVerb, "create, list, get or delete")->required()->check(CLI::IsMember({"create", "list", "get", "delete"}));
  appc->add_option("id", appId, "appearance id (get, delete)");
  appc->add_option("--server", aa.server, "HOST:PORT")->required();
  appc->add_option("--avatar", aa.avatar, "avatar name (create; list filter)");
  appc->add_option("--light-scale", aa.lightScale, "illumination x s");
  appc->add_option("--albedo-shift", aa.albedoShift, "RGB delta r,g,b");
  appc->add_option("--albedo-target", aa.albedoTarget, "target mean albedo r,g,b");
  appc->add_flag("--albedo-clamp", aa.albedoClamp, "clamp the edited albedo");
  appc->add_option("--shadow-bones", aa.shadowBones, "bones whose directed occupancy is zeroed, e.g. 13,14,15");

  hvr::client::BatchOptions bo;
  std::string shardSpec;
  auto* batch = app.add_subcommand("batch", "render a job (poses x cameras x appearances) locally or on servers; resumable, shardable");
  batch->add_option("job", bo.job, "JOB.json (docs/batch.md)")->required()->check(CLI::ExistingFile);
  batch->add_option("--shard", shardSpec, "i/n: render frames with index % n == i (default JOB_COMPLETION_INDEX/COUNT, else 0/1)");
  batch->add_flag("--quiet", bo.quiet, "no progress bar");
  batch->add_option("--max-frames", bo.maxFrames, "stop after N frames (a job cut short resumes on the next run)");

  std::string evalPred, evalGt;
  auto* evalCmd = app.add_subcommand("eval", "PSNR and SSIM (reference evaluation: 8-bit, full frame) of renders against ground truth");
  evalCmd->add_option("--pred", evalPred, "folder of rendered frames (*.exr, *.png)")->required()->check(CLI::ExistingDirectory);
  evalCmd->add_option("--gt", evalGt, "folder of ground-truth images with the same stems (*.png, *.jpg, *.exr)")->required()->check(CLI::ExistingDirectory);

  std::string avatarsServer, avatarsDir = std::filesystem::path(hvr::defaultAsset(hvr::kDefaultAvatarRel)).parent_path().string();
  auto* avatarsCmd = app.add_subcommand("avatars", "list avatars: a folder's *.avatar.safetensors (default: the shipped ones) or a server's");
  avatarsCmd->add_option("--server", avatarsServer, "HOST:PORT: list what hvr-server serves (ListAvatars)");
  avatarsCmd->add_option("--dir", avatarsDir, "folder of *.avatar.safetensors")->check(CLI::ExistingDirectory);
  // What a frame looks like and what is written, for streams as for `hvr render`: the texture edit
  // (inline or a stored appearance), the layers, half floats, PNG previews.
  for (auto [sub, args] : {std::pair{seq, &sa}, {live, &la}}) {
    sub->add_option("--appearance", args->appearance, "server appearance id (instead of inline edit flags)");
    sub->add_option("--light-scale", args->lightScale, "texture edit: illumination x s")->check(CLI::Range(0.f, 100.f));
    sub->add_option("--albedo-shift", args->albedoShift, "texture edit: RGB delta added to the albedo, e.g. 0.1,0,-0.05");
    sub->add_option("--albedo-target", args->albedoTarget, "texture edit: target foreground mean albedo, e.g. 0.6,0.45,0.4");
    sub->add_flag("--albedo-clamp", args->albedoClamp, "clamp the edited albedo to [0, 1]");
    sub->add_option("--shadow-bones", args->shadowBones, "texture edit: bones whose directed occupancy is set to 0, e.g. 13,14,15");
    sub->add_option("--layers", args->layers, "output layers: rgba albedo illum depth normal occupancy");
    sub->add_flag("--half", args->half, "half-float layers");
    sub->add_flag("--png-previews", args->pngPreviews, "an 8-bit sRGB PNG beside each EXR");
  }
  live->add_option("--encoding", la.encoding, "zip, piz, none, dwaa or png");
  // Transport security of every command that talks to hvr-server.
  hvr::client::ClientSecurity sec;
  for (CLI::App* sub : {render, seq, live, appc, batch, avatarsCmd, meshCmd}) {
    sub->add_option("--tls-ca", sec.tlsCa, "PEM CA bundle: connect with TLS and verify the server")->envname("HVR_TLS_CA")->check(CLI::ExistingFile);
    sub->add_option("--tls-cert", sec.tlsCert, "PEM client certificate (mTLS; implies TLS)")->envname("HVR_TLS_CERT")->check(CLI::ExistingFile);
    sub->add_option("--tls-key", sec.tlsKey, "PEM private key of --tls-cert")->envname("HVR_TLS_KEY")->check(CLI::ExistingFile);
    sub->add_option("--token-file", sec.tokenFile, "file whose first line is the bearer token")->envname("HVR_TOKEN_FILE")->check(CLI::ExistingFile);
  }

  std::string infoPath;
  hvr::client::TrainDataCommands trainData;
  trainData.add(app);
  CalibrateArgs cal;
  auto* calCmd = app.add_subcommand("calibrate", "measure an avatar's fast-sampling shell margins from its occupancy field and store them");
  calCmd->add_option("avatar", cal.avatar, "avatar (*.avatar.safetensors, updated in place unless -o; or a latest.tar with -o)")->required()->check(CLI::ExistingFile);
  calCmd->add_option("-o,--out", cal.out, "write the calibrated avatar here");
  calCmd->add_option("--poses", cal.poses, "calibration poses (rest, 8 pose-prior key poses, then prior samples)")->check(CLI::Range(1, 1000));
  calCmd->add_option("--probes", cal.probes, "probed vertices per pose")->check(CLI::Range(1, 1000000));
  calCmd->add_option("--seed", cal.seed, "seed of the probe selection and part samples");
  auto* info = app.add_subcommand("info", "summarise an asset file");
  info->add_option("file", infoPath)->required()->check(CLI::ExistingFile);
  bool infoWriteDigest = false;
  info->add_flag("--write-digest", infoWriteDigest,
                 "safetensors written by another tool: check that it loads, then rewrite it (atomically) with hvr's integrity digest");

  CLI11_PARSE(app, argc, argv);
  try {
    hvr::client::setClientSecurity(sec);
    std::unique_ptr<tbb::global_control> gc;
    if (ra.threads > 0) gc = std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism, size_t(ra.threads));
    if (*render) checkRenderFlags(*render, ra);
    for (auto [cmd, args] : {std::pair{seq, &sa}, {live, &la}})
      if (*cmd && !args->camera.empty() && cmd->count("--size"))
        hvr::fail(kSizeWithCamera);
    if (*render && !ra.server.empty()) {
      if (ra.avatar.empty()) ra.avatar = hvr::client::soleRemoteAvatar(ra.server);  // (an error naming them when several)
      return hvr::client::remoteRender(toRemote(ra));
    }
    for (auto [sub, args] : {std::pair{seq, &sa}, {live, &la}}) {
      if (!*sub) continue;
      for (const char* f : {"--light-scale", "--albedo-shift", "--albedo-target", "--albedo-clamp", "--shadow-bones"})
        if (!args->appearance.empty() && sub->count(f)) hvr::fail(f, " conflicts with --appearance (the appearance holds the edit; give one or the other)");
      if (args->pngPreviews && args->encoding == "png") hvr::fail("--png-previews applies to EXR output (--encoding png already writes PNG frames)");
    }
    for (auto [sub, args] : {std::pair{seq, &sa}, {live, &la}})
      if (*sub && args->avatar.empty()) args->avatar = hvr::client::soleRemoteAvatar(args->server);
    if (*seq) return hvr::client::remoteSequence(toRemote(sa), seqPoses, seqOut);
    if (*live) {
      auto r = toRemote(la);
      r.rate = liveRate;
      r.preview = livePreview;
      return hvr::client::remoteLive(r, liveOut);
    }
    if (*appc) {
      if ((appVerb == "get" || appVerb == "delete") && appId.empty()) hvr::fail("appearance ", appVerb, " needs an id");
      if (appVerb == "create" && aa.avatar.empty()) hvr::fail("appearance create needs --avatar");
      return hvr::client::appearanceCommand(aa.server, appVerb, aa.avatar, appId, toRemote(aa));
    }
    if (*batch) {
      if (!shardSpec.empty()) {
        auto slash = shardSpec.find('/');
        try {
          if (slash == std::string::npos) throw 1;
          bo.shard = std::stoi(shardSpec.substr(0, slash));
          bo.shards = std::stoi(shardSpec.substr(slash + 1));
        } catch (...) {
          hvr::fail("--shard is '", shardSpec, "', expected i/n");
        }
      }
      return hvr::client::runBatch(bo);
    }
    if (*render) {
      // Without --avatar / --hand the shipped default avatar / hand (locally; a server's avatar must be named).
      if (isNeural(ra)) {
        if (ra.avatar.empty() && ra.server.empty()) ra.avatar = hvr::defaultAsset(hvr::kDefaultAvatarRel);
        return runNeuralRender(ra);
      }
      if (!ra.avatar.empty()) hvr::fail("--avatar is for --mode neural; --mode mesh renders --hand (default: the shipped default hand)");
      return runMeshRender(ra);  // without --hand: the shipped default hand of the pose's side
    }
    if (*impGltf) {
      hvr::GltfImportOptions o;
      o.name = gltfName;
      o.license = gltfLicense;
      hvr::HandModel m = hvr::importGltfHand(gltfIn, o);
      ensureParent(gltfOut);
      m.save(gltfOut);
      std::printf("hvr import gltf: %s -> %s (%d vertices, %d faces, %d betas, side %s)\n", gltfIn.c_str(), gltfOut.c_str(),
                  m.numVertices(), int(m.faces.rows()), m.numBetas(), hvr::sideName(m.side));
      return 0;
    }
    if (*avatarsCmd) {
      if (!avatarsServer.empty()) return hvr::client::listRemoteAvatars(avatarsServer);
      return listLocalAvatars(avatarsDir);
    }
    if (*info) {
      if (infoWriteDigest) {
        hvr::TensorFile f = hvr::readSafetensors(infoPath);  // a digest it has is checked here
        const std::string fmt = f.meta("format");
        if (fmt.rfind("hvr.avatar", 0) == 0) hvr::Avatar::fromTensorFile(f, infoPath);
        if (fmt.rfind("hvr.hand", 0) == 0) hvr::HandModel::fromTensorFile(f, infoPath);
        hvr::writeSafetensors(infoPath, f);
        std::printf("%s: wrote %s\n", infoPath.c_str(), hvr::tensorFileDigest(f).c_str());
      }
      return runInfo(infoPath);
    }
    if (*calCmd) return runCalibrate(cal);
    if (int rc = 0; trainData.run(&rc)) return rc;
    if (*evalCmd) {
      std::vector<std::filesystem::path> preds;
      for (auto& e : std::filesystem::directory_iterator(evalPred))
        if (e.path().extension() == ".exr" || e.path().extension() == ".png") preds.push_back(e.path());
      std::sort(preds.begin(), preds.end());
      double sp = 0, ss = 0;
      int n = 0;
      for (auto& p : preds) {
        std::string gt;
        for (const char* ext : {".png", ".jpg", ".exr"}) {
          auto c = std::filesystem::path(evalGt) / (p.stem().string() + ext);
          if (std::filesystem::exists(c)) { gt = c.string(); break; }
        }
        if (gt.empty()) { std::fprintf(stderr, "hvr eval: no ground truth for %s\n", p.filename().c_str()); continue; }
        hvr::RgbImage a = hvr::quantize8(hvr::readRgb(p.string())), b = hvr::quantize8(hvr::readRgb(gt));
        const double ps = hvr::psnr(a, b), si = hvr::ssim(a, b);
        std::printf("%-32s PSNR %7.3f dB  SSIM %.4f\n", p.filename().c_str(), ps, si);
        sp += ps; ss += si; ++n;
      }
      if (n == 0) hvr::fail("hvr eval: no frame pairs found");
      std::printf("mean over %d frames: PSNR %.3f dB, SSIM %.4f (LPIPS needs VGG weights: not computed)\n", n, sp / n, ss / n);
      return 0;
    }
    if (*impOff) {
      ensureParent(offOut);
      if (!offPairof.empty()) {
        auto f = hvr::importPairofCheckpoint(offPairof);
        hvr::writeSafetensors(offOut, f);
        std::printf("hvr import official: %s -> %s (%zu PairOF tensors)\n", offPairof.c_str(), offOut.c_str(), f.tensors.size());
        return 0;
      }
      if (!offLbs.empty()) {
        if (offHand.empty()) hvr::fail("--lbs-weights needs --hand BASE.hand.safetensors (the hand the weights were optimised for)");
        auto hd = hvr::importLbsWeights(offLbs, hvr::HandModel::load(offHand));
        hd.save(offOut);
        std::printf("hvr import official: %s + %s -> %s (%d vertices)\n", offLbs.c_str(), offHand.c_str(), offOut.c_str(), hd.numVertices());
        return 0;
      }
      if (offIn.empty()) hvr::fail("hvr import official needs latest.tar, --pairof or --lbs-weights");
      std::map<std::string, std::string> ov;
      if (!offConfig.empty()) {
        std::ifstream f(offConfig);
        if (!f) hvr::fail("cannot open --config '", offConfig, "'");
        nlohmann::json j;
        try { j = nlohmann::json::parse(f); } catch (const std::exception& e) { hvr::fail(offConfig, ": not valid JSON: ", e.what()); }
        if (!j.is_object()) hvr::fail(offConfig, ": expected a JSON object of settings");
        for (auto& [k, v] : j.items()) ov[k] = v.is_string() ? v.get<std::string>() : v.dump();
      }
      for (auto& kv : offSet) {
        auto eq = kv.find('=');
        if (eq == std::string::npos || eq == 0) hvr::fail("--set '", kv, "' is not KEY=VALUE");
        ov[kv.substr(0, eq)] = kv.substr(eq + 1);
      }
      auto f = hvr::importOfficialAvatar(offIn, ov);
      hvr::writeSafetensors(offOut, f);
      std::printf("hvr import official: %s -> %s (%zu tensors, name %s)\n", offIn.c_str(), offOut.c_str(), f.tensors.size(), f.meta("name").c_str());
      if (offCalibrate) {
        CalibrateArgs c;
        c.avatar = offOut;
        return runCalibrate(c);
      }
      std::printf("  fast sampling needs its shell margins: hvr calibrate %s (or import with --calibrate)\n", offOut.c_str());
      return 0;
    }
    if (*impMano) {
      hvr::ManoImportOptions o;
      o.name = manoName;
      o.forceSide = manoSide;
      if (!manoTips.empty()) {
        const std::vector<int> tips = hvr::client::parseIntList(manoTips, "--tips", 0, std::numeric_limits<int>::max(), 5);
        std::copy(tips.begin(), tips.end(), o.tipIds.begin());
      }
      hvr::HandModel m = hvr::importManoPickle(manoIn, o);
      if (manoHd) m = hvr::buildManoHD(m, 2);
      ensureParent(manoOut);
      m.save(manoOut);
      std::printf("hvr import mano: %s -> %s (%d vertices, %d faces, %d betas, side %s)\n", manoIn.c_str(), manoOut.c_str(),
                  m.numVertices(), int(m.faces.rows()), m.numBetas(), hvr::sideName(m.side));
      return 0;
    }
    if (*hdCmd) {
      hvr::HandModel hd = hvr::buildManoHD(hvr::HandModel::load(hdIn), hdLevels);
      ensureParent(hdOut);
      hd.save(hdOut);
      std::printf("hvr hd: %s -> %s (%d vertices, %d faces, %zu-vertex wrist loop)\n", hdIn.c_str(), hdOut.c_str(), hd.numVertices(),
                  int(hd.faces.rows()), hd.seal_loop.size());
      return 0;
    }
    if (*meshCmd && !meshArgs.server.empty()) {
      hvr::client::RemoteMesh rm;
      rm.server = meshArgs.server;
      rm.avatar = meshArgs.avatar.empty() ? "default_right" : meshArgs.avatar;
      rm.pose = meshArgs.pose.empty() ? hvr::defaultAsset(hvr::kDefaultPoseRel) : meshArgs.pose;
      rm.out = meshArgs.out;
      rm.resolution = meshArgs.resolution;
      rm.level = meshArgs.level;
      rm.noColour = meshArgs.noColour;
      rm.seed = meshArgs.seed;
      rm.deadline = meshArgs.deadline;
      return hvr::client::remoteMesh(rm);
    }
    if (*meshCmd) return runMesh(meshArgs);
    if (*bench) return runBench(ba, threadList, benchJson, benchSampling, benchRepeat);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "hvr: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
