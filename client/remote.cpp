// The gRPC client side of the CLI: render, sequence, live, mesh, avatars and appearances against a
// server, one section per command (~530 lines, sharing the helpers below). The batch runner is in
// client/batch.cpp; the helpers both use are declared in client/remote_internal.h.
#include "client/remote.h"
#include "client/remote_internal.h"

#include <grpcpp/grpcpp.h>
#include <zlib.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <mutex>
#include <optional>
#include <set>
#include <sstream>
#include <thread>

#include "client/batch_job.h"
#include "client/progress.h"
#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/data/interhand.h"
#include "core/geometry/camera.h"
#include "core/hand/pose.h"
#include "core/render/frame_cache.h"
#include "core/render/mesh_export.h"
#include "core/render/neural_render.h"
#include "hvr/v1/hvr.grpc.pb.h"
#include "proto/edit.h"
#include "proto/request.h"
#include "proto/status.h"

namespace hvr::client {

namespace pb = hvr::v1;
using Clock = std::chrono::steady_clock;

std::vector<int> parseIntList(const std::string& s, const char* flag, int lo, int hi, size_t n) {
  std::vector<int> v;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    int x = 0;
    size_t k = 0;
    try {
      x = std::stoi(item, &k);
    } catch (...) {
      k = 0;
    }
    if (k == 0 || k != item.size() || x < lo || x > hi)
      fail(flag, " entry '", item, "' is not an integer in ", lo, "..", hi);
    v.push_back(x);
  }
  if (n > 0 && v.size() != n)
    fail(flag, " needs exactly ", n, " comma-separated integers, got ", v.size());
  return v;
}

std::vector<float> parseFloatList(const std::string& s, const char* flag, size_t n) {
  if (s.empty()) return {};
  std::vector<float> v;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      size_t k;
      v.push_back(std::stof(item, &k));
      if (k != item.size()) throw 1;
    } catch (...) {
      fail(flag, " is '", s, "', expected ", n, " comma-separated numbers");
    }
  }
  if (v.size() != n) fail(flag, " is '", s, "', expected ", n, " comma-separated numbers");
  for (float x : v)
    if (!std::isfinite(x)) fail(flag, " is '", s, "', expected finite numbers");
  return v;
}

// Helpers shared with the batch runner (client/batch.cpp): declared in client/remote_internal.h.
namespace detail {

// The sRGB PNG preview beside an EXR just written (same stem), from the file.
void writePngBeside(const std::string& exrPath) {
  writePng(std::filesystem::path(exrPath).replace_extension(".png").string(), readExr(exrPath));
}

void fillPose(const HandPose& p, pb::Pose* out) {
  p.checkForAvatar("pose");
  for (float v : p.hand) out->add_hand_pose(v);
  for (int i = 0; i < 3; ++i) out->add_global_orient(p.global_orient[i]);
  for (int i = 0; i < 3; ++i) out->add_transl(p.transl[i]);
  if (p.translOrigin != TranslOrigin::Mano)
    out->set_transl_origin(translOriginName(p.translOrigin));
  if (p.side == Side::Left) out->set_side("left");
}

void fillCamera(const Camera& c, pb::Camera* out) {
  api::writeCamera(c.K(), c.width, c.height, out, &c.R, &c.t);
}

pb::Encoding encodingOf(const std::string& s) {
  if (s == "piz") return pb::ENCODING_EXR_PIZ;
  if (s == "zip") return pb::ENCODING_EXR_ZIP;
  if (s == "none") return pb::ENCODING_EXR_NONE;
  if (s == "dwaa") return pb::ENCODING_EXR_DWAA;
  if (s == "png") return pb::ENCODING_PNG;
  fail("--encoding is '", s, "', expected piz, zip, none, dwaa or png");
}

pb::RenderOptions makeOptions(const RemoteRender& r) {
  pb::RenderOptions o;
  if (r.sampling != "reference" && r.sampling != "fast")
    fail("--sampling is '", r.sampling, "', expected reference or fast");
  o.set_sampling(r.sampling == "fast" ? pb::SAMPLING_FAST : pb::SAMPLING_REFERENCE);
  if (r.precision == "auto")
    o.set_precision(pb::PRECISION_AUTO);
  else if (r.precision == "f32")
    o.set_precision(pb::PRECISION_F32);
  else if (r.precision == "bf16")
    o.set_precision(pb::PRECISION_BF16);
  else
    fail("--precision is '", r.precision, "', expected f32, bf16 or auto");
  if (r.sampling == "reference" && r.precision == "bf16")
    fail("--precision bf16 needs --sampling fast (reference sampling always runs f32)");
  o.set_samples(uint32_t(r.samples));
  o.set_seed(r.seed);
  if (!r.appearance.empty())
    o.set_appearance_id(r.appearance);
  else
    fillEdit(editJsonFromFlags(r), o.mutable_edit());
  o.mutable_output()->set_encoding(encodingOf(r.encoding));
  o.mutable_output()->set_half(r.half);
  for (auto& l : r.layers) o.mutable_output()->add_layers(l);
  o.set_bone_occupancy(r.boneOccupancy);
  return o;
}

pb::Frame makeFrame(const HandPose& pose, const std::string& cameraPath, int size, float distance) {
  pb::Frame f;
  fillPose(pose, f.mutable_pose());
  if (!cameraPath.empty()) fillCamera(Camera::load(cameraPath), f.mutable_camera());
  f.set_size(uint32_t(size));
  f.set_distance(distance);
  return f;
}

struct Security {
  bool tls = false;
  grpc::SslCredentialsOptions ssl;
  std::string token;
};
Security& security() {
  static Security s;
  return s;
}

std::string readPem(const std::string& path, const char* flag) {
  try {
    auto b = readFileBytes(path, 1 << 20);
    return std::string(b.begin(), b.end());
  } catch (const std::exception& e) {
    fail(flag, ": ", e.what());
  }
}

std::unique_ptr<pb::HandRenderer::Stub> stubFor(const std::string& server) {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(8 << 20);
  // Per-call balancing over every address a name resolves to (a headless Service's pods).
  args.SetServiceConfigJSON(R"({"loadBalancingConfig": [{"round_robin": {}}]})");
  auto creds =
      security().tls ? grpc::SslCredentials(security().ssl) : grpc::InsecureChannelCredentials();
  return pb::HandRenderer::NewStub(grpc::CreateCustomChannel(server, creds, args));
}

// Every call: its deadline and, when a token is configured, the authorization metadata.
void setDeadline(grpc::ClientContext* ctx, double s) {
  if (!security().token.empty()) ctx->AddMetadata("authorization", "Bearer " + security().token);
  ctx->set_deadline(std::chrono::system_clock::now() +
                    std::chrono::milliseconds(int64_t(s * 1000)));
}

void check(const grpc::Status& s, const std::string& what) {
  if (!s.ok())
    fail(what, " failed: ", api::statusCodeName(int(s.error_code())), ": ", s.error_message());
}

}  // namespace detail

using namespace detail;

void ensureParent(const std::string& path) {
  auto p = std::filesystem::path(path).parent_path();
  if (!p.empty()) std::filesystem::create_directories(p);
}

nlohmann::json editJsonFromFlags(const RemoteRender& r) {
  nlohmann::json e = nlohmann::json::object();
  if (r.lightScale != 1.f) e["light_scale"] = r.lightScale;
  if (!r.albedoShift.empty())
    e["albedo_shift"] = parseFloatList(r.albedoShift, "--albedo-shift", 3);
  if (!r.albedoTarget.empty())
    e["albedo_target"] = parseFloatList(r.albedoTarget, "--albedo-target", 3);
  if (r.albedoClamp) e["albedo_clamp"] = true;
  if (!r.shadowBones.empty()) {
    std::vector<int> b;
    for (float x :
         parseFloatList(r.shadowBones, "--shadow-bones",
                        size_t(std::count(r.shadowBones.begin(), r.shadowBones.end(), ',') + 1)))
      b.push_back(int(x));
    e["shadow_bones"] = b;
  }
  return e;
}

void setClientSecurity(const ClientSecurity& c) {
  Security& s = security();
  s = Security{};
  if (c.tlsCert.empty() != c.tlsKey.empty())
    fail("--tls-cert and --tls-key go together (client certificate for mTLS)");
  if (!c.tlsCa.empty()) s.ssl.pem_root_certs = readPem(c.tlsCa, "--tls-ca");
  if (!c.tlsCert.empty()) {
    s.ssl.pem_cert_chain = readPem(c.tlsCert, "--tls-cert");
    s.ssl.pem_private_key = readPem(c.tlsKey, "--tls-key");
  }
  s.tls = !c.tlsCa.empty() || !c.tlsCert.empty();
  if (!c.tokenFile.empty()) {
    std::string t = readPem(c.tokenFile, "--token-file");
    t = t.substr(0, t.find_first_of("\r\n"));
    while (!t.empty() && (t.back() == ' ' || t.back() == '\t')) t.pop_back();
    if (t.empty())
      fail("--token-file '", c.tokenFile, "': the first line is empty, expected the token");
    s.token = t;
  }
}

api::ResolvedFrame resolveLocal(const RemoteRender& r, const Avatar& av) {
  const HandPose pose = r.pose.empty() ? HandPose::fromJson("{}") : HandPose::load(r.pose);
  const pb::Frame f = makeFrame(pose, r.camera, r.size, r.distance);
  const pb::RenderOptions o = makeOptions(r);
  api::ResolvedFrame rf;
  const grpc::Status s = api::resolveFrame(f, o, r.avatar, av, api::RequestLimits{kMaxImageSide},
                                           "request", nullptr, &rf);
  if (!s.ok()) fail(s.error_message());
  return rf;
}

int remoteRender(const RemoteRender& r) {
  auto stub = stubFor(r.server);
  pb::RenderRequest q;
  q.set_avatar(r.avatar);
  HandPose pose = r.pose.empty() ? HandPose::fromJson("{}") : HandPose::load(r.pose);
  *q.mutable_frame() = makeFrame(pose, r.camera, r.size, r.distance);
  *q.mutable_options() = makeOptions(r);
  grpc::ClientContext ctx;
  setDeadline(&ctx, r.deadline);
  auto t0 = Clock::now();
  auto rd = stub->Render(&ctx, q);
  auto frames = receive(rd.get());
  check(rd->Finish(), "Render");
  if (frames.size() != 1) fail("Render returned ", frames.size(), " frames");
  ensureParent(r.out);
  writeFileAtomic(r.out, frames[0].bytes.data(), frames[0].bytes.size());
  const auto& h = frames[0].header;
  std::printf(
      "hvr render: %s on %s %ux%u -> %s (%zu bytes, %s); server frame state %.0f ms, render %.0f "
      "ms, %lld samples; round trip %.0f ms\n",
      r.avatar.c_str(), r.server.c_str(), h.width(), h.height(), r.out.c_str(),
      frames[0].bytes.size(), h.encoding().c_str(), h.frame_state_ms(), h.render_ms(),
      (long long)h.samples(), std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  return 0;
}

int remoteSequence(const RemoteRender& r, const std::string& posesFile, const std::string& outDir) {
  auto stub = stubFor(r.server);
  pb::RenderSequenceRequest q;
  q.set_avatar(r.avatar);
  for (auto& p : readPoses(posesFile)) *q.add_frames() = makeFrame(p, r.camera, r.size, r.distance);
  *q.mutable_options() = makeOptions(r);
  if (r.framing == "union")
    q.set_framing(pb::FRAMING_UNION);
  else if (r.framing == "first")
    q.set_framing(pb::FRAMING_FIRST);
  else if (r.framing == "each")
    q.set_framing(pb::FRAMING_EACH);
  else
    fail("--framing is '", r.framing, "', expected union, first or each");
  grpc::ClientContext ctx;
  setDeadline(&ctx, r.deadline);
  std::filesystem::create_directories(outDir);
  const std::string ext = r.encoding == "png" ? ".png" : ".exr";
  auto rd = stub->RenderSequence(&ctx, q);
  size_t n = 0;
  Progress bar("hvr sequence: frames", size_t(q.frames_size()));
  receive(rd.get(), [&](Received& f) {
    char name[64];
    std::snprintf(name, sizeof name, "frame_%06u%s", f.header.index(), ext.c_str());
    writeFileAtomic(outDir + "/" + name, f.bytes.data(), f.bytes.size());
    if (r.pngPreviews) writePngBeside(outDir + "/" + name);
    ++n;
    bar.update(n);
  });
  bar.finish();
  check(rd->Finish(), "RenderSequence");
  std::printf("hvr sequence: %zu frames -> %s\n", n, outDir.c_str());
  return 0;
}

int remoteLive(const RemoteRender& r, const std::string& outDir) {
  auto stub = stubFor(r.server);
  grpc::ClientContext ctx;
  setDeadline(&ctx, r.deadline);
  auto rw = stub->RenderLive(&ctx);
  std::filesystem::create_directories(outDir);
  const pb::RenderOptions opts = makeOptions(r);
  const auto tStart = Clock::now();
  std::thread writer([&] {
    std::string line;
    uint64_t id = 0;
    while (std::getline(std::cin, line)) {
      if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
      if (r.rate > 0)  // pace the poses as a tracker would deliver them
        std::this_thread::sleep_until(
            tStart + std::chrono::microseconds(int64_t(1e6 * double(id) / r.rate)));
      pb::LiveRequest q;
      q.set_pose_id(id);
      try {
        *q.mutable_render()->mutable_frame() =
            makeFrame(HandPose::fromJson(line, "stdin pose " + std::to_string(id)), r.camera,
                      r.size, r.distance);
      } catch (const std::exception& e) {
        std::fprintf(stderr, "hvr live: skipping pose %llu: %s\n", (unsigned long long)id,
                     e.what());
        ++id;
        continue;
      }
      if (id == 0) {
        q.mutable_render()->set_avatar(r.avatar);
        *q.mutable_render()->mutable_options() = opts;
        q.set_preview_scale(uint32_t(r.preview));
      }
      ++id;
      if (!rw->Write(q)) break;
    }
    rw->WritesDone();
  });
  size_t n = 0, skipped = 0, previews = 0, firsts = 0;
  double renderSum = 0;
  uint64_t lastPose = ~uint64_t(0);
  auto tFirst = tStart, tLast = tStart, tLastFirst = tStart;
  size_t errors = 0;
  std::string lastError;
  receive(rw.get(), [&](Received& f) {
    if (f.header.error_code() !=
        0) {  // this pose could not be rendered, or the server is closing the stream
      ++errors;
      lastError = std::string(api::statusCodeName(int(f.header.error_code()))) + ": " +
                  f.header.error_message();
      std::fprintf(stderr, "hvr live: pose %llu: %s\n", (unsigned long long)f.header.pose_id(),
                   lastError.c_str());
      return;
    }
    const auto now = Clock::now();
    if (n == 0) tFirst = now;
    tLast = now;
    renderSum += f.header.render_ms() + f.header.frame_state_ms();
    if (f.header.pose_id() !=
        lastPose) {  // the first frame of a new pose (its preview, or the full frame)
      ++firsts;
      tLastFirst = now;
      lastPose = f.header.pose_id();
    }
    char name[64];
    std::snprintf(name, sizeof name, f.header.preview() ? "pose_%06llu.preview%s" : "pose_%06llu%s",
                  (unsigned long long)f.header.pose_id(), r.encoding == "png" ? ".png" : ".exr");
    writeFileAtomic(outDir + "/" + name, f.bytes.data(), f.bytes.size());
    if (r.pngPreviews) writePngBeside(outDir + "/" + name);
    ++n;
    previews += f.header.preview();
    skipped += size_t(f.header.skipped_pose_ids_size());
    std::printf("hvr live: pose %llu%s -> %s/%s (%ux%u, %.0f ms, %d skipped before it)\n",
                (unsigned long long)f.header.pose_id(), f.header.preview() ? " preview" : "",
                outDir.c_str(), name, f.header.width(), f.header.height(), f.header.render_ms(),
                f.header.skipped_pose_ids_size());
    std::fflush(stdout);
  });
  writer.join();
  const grpc::Status st = rw->Finish();
  if (!st.ok() && !lastError.empty())
    fail("RenderLive ended: ", lastError);  // the server said why before it closed
  check(st, "RenderLive");
  const double span = std::chrono::duration<double>(tLast - tFirst).count();
  const double spanFirst = std::chrono::duration<double>(tLastFirst - tFirst).count();
  std::printf(
      "hvr live: %zu frames (%zu previews), %zu poses skipped (newest pose wins); %.2f frames/s "
      "and %.2f new poses shown/s "
      "between the first and the last frame; %.1f ms server time per frame\n",
      n, previews, skipped, n > 1 && span > 0 ? double(n - 1) / span : 0.0,
      firsts > 1 && spanFirst > 0 ? double(firsts - 1) / spanFirst : 0.0,
      n ? renderSum / double(n) : 0.0);
  if (errors)
    std::fprintf(stderr, "hvr live: %zu pose(s) could not be rendered (see above)\n", errors);
  return errors ? 1 : 0;
}

int remoteMesh(const RemoteMesh& m) {
  pb::ExportMeshRequest q;
  q.set_avatar(m.avatar);
  fillPose(m.pose.empty() ? HandPose::fromJson("{}") : HandPose::load(m.pose), q.mutable_pose());
  q.set_resolution(uint32_t(m.resolution));
  q.set_level(m.level);
  q.set_no_colour(m.noColour);
  q.set_seed(m.seed);
  const MeshFormat f = meshFormatOf(m.out);
  q.set_format(f == MeshFormat::Ply   ? pb::MESH_FORMAT_PLY
               : f == MeshFormat::Obj ? pb::MESH_FORMAT_OBJ
                                      : pb::MESH_FORMAT_GLB);
  auto stub = stubFor(m.server);
  grpc::ClientContext ctx;
  setDeadline(&ctx, m.deadline);
  auto rd = stub->ExportMesh(&ctx, q);
  pb::MeshChunk c;
  pb::MeshHeader h;
  std::string bytes;
  bool last = false;
  while (rd->Read(&c)) {
    if (c.has_header()) h = c.header();
    if (c.offset() != bytes.size())
      fail("ExportMesh: chunk at offset ", c.offset(), ", expected ", bytes.size());
    bytes += c.data();
    last = c.last();
  }
  check(rd->Finish(), "ExportMesh");
  if (!last || bytes.size() != h.encoded_bytes())
    fail("ExportMesh: the stream ended after ", bytes.size(), " of ", h.encoded_bytes(), " bytes");
  ensureParent(m.out);
  writeFileAtomic(m.out, bytes.data(), bytes.size());
  std::printf(
      "hvr mesh: %s on %s -> %s\n  %u vertices, %u triangles, %s, voxel %.2f mm; queue %.0f ms, "
      "mesh %.0f ms\n",
      m.avatar.c_str(), m.server.c_str(), m.out.c_str(), h.vertices(), h.triangles(),
      h.closed() ? "closed" : "NOT closed", 1e3 * h.voxel_m(), h.queue_ms(), h.mesh_ms());
  return 0;
}

namespace {
pb::ListAvatarsResponse remoteAvatars(const std::string& server) {
  auto stub = stubFor(server);
  grpc::ClientContext ctx;
  setDeadline(&ctx, 30);
  pb::ListAvatarsRequest q;
  pb::ListAvatarsResponse resp;
  check(stub->ListAvatars(&ctx, q, &resp), "ListAvatars");
  return resp;
}
}  // namespace

int listRemoteAvatars(const std::string& server) {
  const pb::ListAvatarsResponse resp = remoteAvatars(server);
  std::printf("%zu avatar(s) served by %s\n", size_t(resp.avatars_size()), server.c_str());
  for (auto& a : resp.avatars())
    std::printf("  %-24s %-5s %6u vertices  %s\n", a.name().c_str(), a.side().c_str(), a.vertices(),
                a.source().substr(0, 80).c_str());
  return 0;
}

std::string soleRemoteAvatar(const std::string& server) {
  const pb::ListAvatarsResponse resp = remoteAvatars(server);
  if (resp.avatars_size() == 1) return resp.avatars(0).name();
  std::string names;
  for (auto& a : resp.avatars()) names += (names.empty() ? "" : ", ") + a.name();
  fail("--server without --avatar: ", server, " serves ", resp.avatars_size(), " avatars",
       names.empty() ? "" : " (" + names + ")", "; name one with --avatar NAME");
}

int appearanceCommand(const std::string& server, const std::string& verb, const std::string& avatar,
                      const std::string& id, const RemoteRender& r) {
  auto stub = stubFor(server);
  grpc::ClientContext ctx;
  setDeadline(&ctx, 30);
  auto show = [](const pb::Appearance& a) {
    std::printf("%s avatar=%s edit=%s\n", a.id().c_str(), a.avatar().c_str(),
                a.edit().ShortDebugString().c_str());
  };
  if (verb == "create") {
    pb::CreateAppearanceRequest q;
    q.set_avatar(avatar);
    fillEdit(editJsonFromFlags(r), q.mutable_edit());
    pb::Appearance a;
    check(stub->CreateAppearance(&ctx, q, &a), "CreateAppearance");
    show(a);
  } else if (verb == "list") {
    pb::ListAppearancesRequest q;
    q.set_avatar(avatar);
    pb::ListAppearancesResponse resp;
    check(stub->ListAppearances(&ctx, q, &resp), "ListAppearances");
    for (auto& a : resp.appearances()) show(a);
  } else if (verb == "get") {
    pb::GetAppearanceRequest q;
    q.set_id(id);
    pb::Appearance a;
    check(stub->GetAppearance(&ctx, q, &a), "GetAppearance");
    show(a);
  } else if (verb == "delete") {
    pb::DeleteAppearanceRequest q;
    q.set_id(id);
    pb::DeleteAppearanceResponse resp;
    check(stub->DeleteAppearance(&ctx, q, &resp), "DeleteAppearance");
    std::printf("deleted %s\n", id.c_str());
  } else {
    fail("appearance verb '", verb, "', expected create, list, get or delete");
  }
  return 0;
}

}  // namespace hvr::client
