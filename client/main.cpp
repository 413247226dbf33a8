// hvr: the command-line tool (local renders, import, info, bench).
#include <CLI/CLI.hpp>
#include <tbb/global_control.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <iostream>

#include "core/camera.h"
#include "core/error.h"
#include "core/gltf_import.h"
#include "core/hand_model.h"
#include "core/image_io.h"
#include "core/mano_hd.h"
#include "core/mesh_render.h"
#include "core/pose.h"
#include "core/safetensors.h"
#include "core/torch_checkpoint.h"
#include "core/zip_reader.h"

namespace {

using Clock = std::chrono::steady_clock;
double msSince(Clock::time_point t0) { return std::chrono::duration<double, std::milli>(Clock::now() - t0).count(); }

struct RenderArgs {
  std::string mode = "mesh", hand, avatar, pose, camera, out = "out/frame.exr", png, compression = "piz";
  int size = 256, threads = 0, hdLevels = 2;
  uint64_t seed = 0;
};

void ensureParent(const std::string& path) {
  auto p = std::filesystem::path(path).parent_path();
  if (!p.empty()) std::filesystem::create_directories(p);
}

int runMeshRender(const RenderArgs& a) {
  using namespace hvr;
  auto t0 = Clock::now();
  HandModel base = HandModel::load(a.hand);
  HandModel hd = a.hdLevels > 0 ? buildManoHD(base, a.hdLevels) : base;
  HandPose pose = a.pose.empty() ? HandPose{} : HandPose::load(a.pose);
  if (pose.hand.empty() && pose.pca.empty()) pose.hand.assign(45, 0.f);
  HandOutput o = forwardHand(hd, pose.fullPose(hd), pose.betaVector(hd), pose.transl);
  MatX3f verts = o.vertices;
  MatX3i faces = hd.faces;
  sealMesh(hd.seal_loop, &verts, &faces);
  std::vector<uint8_t> bones = argmaxBones(hd.weights);
  bones.resize(size_t(verts.rows()), 0);  // the seal vertex belongs to the wrist
  Camera cam = a.camera.empty() ? Camera::lookAtPoints(verts, a.size) : Camera::load(a.camera);
  double tPose = msSince(t0);
  auto t1 = Clock::now();
  MeshRenderOptions opt;
  opt.seed = a.seed;
  Image img = renderMesh(verts, faces, bones, cam, opt);
  img.attributes["mode"] = "mesh";
  img.attributes["hand"] = hd.name;
  img.attributes["camera"] = cam.toJson();
  double tRender = msSince(t1);
  ExrCompression comp;
  if (!parseCompression(a.compression, &comp)) fail("--compression is '", a.compression, "', expected none, zip, piz or dwaa");
  ensureParent(a.out);
  writeExr(a.out, img, comp);
  if (!a.png.empty()) {
    ensureParent(a.png);
    writePng(a.png, img);
  }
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

int runInfo(const std::string& path) {
  using namespace hvr;
  {
    auto head = readFileBytes(path, size_t(16) << 30);
    if (looksLikeZip(head.data(), head.size()) || (head.size() > 1 && head[0] == 0x80)) return runTorchInfo(path);
  }
  TensorFile f = readSafetensors(path);
  std::string fmt = f.meta("format", "?");
  std::printf("%s: safetensors, format %s, %zu tensors\n", path.c_str(), fmt.c_str(), f.tensors.size());
  for (auto& [k, v] : f.metadata)
    if (k != "format") std::printf("  meta %-22s %s\n", k.c_str(), v.size() > 120 ? (v.substr(0, 117) + "...").c_str() : v.c_str());
  for (auto& [k, t] : f.tensors) std::printf("  %-56s %-5s %s\n", k.c_str(), dtypeName(t.dtype), shapeStr(t.shape).c_str());
  if (fmt.rfind("hvr.hand", 0) == 0) {
    HandModel m = HandModel::fromTensorFile(f, path);
    std::printf("  check: hand model valid (%d vertices, %d faces, %d betas, side %s, %zu-vertex wrist loop)\n",
                m.numVertices(), int(m.faces.rows()), m.numBetas(), sideName(m.side), m.seal_loop.size());
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"hvr: CPU renderer for HandAvatar-style neural hand avatars"};
  app.require_subcommand(1);
  RenderArgs ra;
  auto* render = app.add_subcommand("render", "render one frame locally");
  render->add_option("--mode", ra.mode, "mesh (preview of the posed MANO-HD mesh)")->check(CLI::IsMember({"mesh"}));
  render->add_option("--hand", ra.hand, "hand model (*.hand.safetensors)")->required();
  render->add_option("--pose", ra.pose, "pose JSON (docs/formats.md); default: rest pose");
  render->add_option("--camera", ra.camera, "camera JSON; default: automatic square framing");
  render->add_option("--size", ra.size, "image side when framing automatically")->check(CLI::Range(8, hvr::kMaxImageSide));
  render->add_option("--hd-levels", ra.hdLevels, "MANO-HD subdivision levels")->check(CLI::Range(0, 3));
  render->add_option("--out", ra.out, "output EXR");
  render->add_option("--png", ra.png, "optional 8-bit PNG preview");
  render->add_option("--compression", ra.compression, "EXR compression: none, zip, piz, dwaa");
  render->add_option("--seed", ra.seed, "seed for ambient-occlusion rays");
  render->add_option("--threads", ra.threads, "worker threads (0 = all cores)");

  std::string gltfIn, gltfOut, gltfName, gltfLicense;
  auto* imp = app.add_subcommand("import", "convert assets into hvr formats");
  imp->require_subcommand(1);
  auto* impGltf = imp->add_subcommand("gltf", "skinned glTF/GLB hand (WebXR joint names) -> *.hand.safetensors");
  impGltf->add_option("input", gltfIn, "GLB or glTF file")->required()->check(CLI::ExistingFile);
  impGltf->add_option("-o,--out", gltfOut, "output hand model")->required();
  impGltf->add_option("--name", gltfName, "model name");
  impGltf->add_option("--license", gltfLicense, "licence notice stored in the metadata");

  std::string infoPath;
  auto* info = app.add_subcommand("info", "summarise an asset file");
  info->add_option("file", infoPath)->required()->check(CLI::ExistingFile);

  CLI11_PARSE(app, argc, argv);
  try {
    std::unique_ptr<tbb::global_control> gc;
    if (ra.threads > 0) gc = std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism, size_t(ra.threads));
    if (*render) return runMeshRender(ra);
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
    if (*info) return runInfo(infoPath);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "hvr: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
