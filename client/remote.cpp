// The gRPC client side of the CLI: render, sequence, live, mesh, avatars and appearances against a
// server, then (the second half, "Batch jobs") the batch system that runs a job's items over
// servers and the local renderer with resumable, sharded manifests. Why one file of ~830 lines: the
// batch runner uses the same connection, deadline, security and chunk-reassembly helpers as the
// commands, which are internal to this file.
#include "client/remote.h"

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

namespace {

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
  out->set_fx(c.fx);
  out->set_fy(c.fy);
  out->set_cx(c.cx);
  out->set_cy(c.cy);
  out->set_width(uint32_t(c.width));
  out->set_height(uint32_t(c.height));
  for (int i = 0; i < 9; ++i) out->add_rotation(c.R(i / 3, i % 3));
  for (int i = 0; i < 3; ++i) out->add_translation(c.t[i]);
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

struct Received {
  pb::FrameHeader header;
  std::vector<uint8_t> bytes;
};

// Reassembles streamed chunks into frames (by index), checking offsets and the declared sizes.
template <typename Reader>
std::vector<Received> receive(Reader* rd, std::function<void(Received&)> onFrame = nullptr) {
  std::vector<Received> frames;
  std::map<uint32_t, Received> open;
  pb::FrameChunk c;
  while (rd->Read(&c)) {
    Received& f = open[c.index()];
    if (c.has_header()) f.header = c.header();
    if (c.offset() != f.bytes.size())
      fail("server stream: chunk of frame ", c.index(), " at offset ", c.offset(), ", expected ",
           f.bytes.size());
    f.bytes.insert(f.bytes.end(), c.data().begin(), c.data().end());
    if (c.last()) {
      if (f.bytes.size() != f.header.encoded_bytes())
        fail("server stream: frame ", c.index(), " has ", f.bytes.size(),
             " bytes, the header announced ", f.header.encoded_bytes());
      if (onFrame) onFrame(f);
      frames.push_back(std::move(f));
      open.erase(c.index());
    }
  }
  return frames;
}

void check(const grpc::Status& s, const std::string& what) {
  if (!s.ok())
    fail(what, " failed: ", api::statusCodeName(int(s.error_code())), ": ", s.error_message());
}

}  // namespace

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

// ---------------------------------------------------------------------------------------------
// Batch jobs.
namespace {

struct JobFrame {
  size_t index, pose, camera, appearance;  // pose = item index
};

uint32_t crcOf(const std::vector<uint8_t>& b) {
  return uint32_t(crc32(0, b.data(), uInt(b.size())));
}

// A job item's frame as every server (and the local renderer) gets it.
pb::Frame itemFrame(const BatchItem& it, int size) {
  pb::Frame fr;
  for (int i = 0; i < 45; ++i) fr.mutable_pose()->add_hand_pose(it.pose45[i]);
  for (int i = 0; i < 3; ++i) fr.mutable_pose()->add_global_orient(it.root[i]);
  for (int i = 0; i < 3; ++i) fr.mutable_pose()->add_transl(it.transl[i]);
  if (it.translOrigin != TranslOrigin::Mano)
    fr.mutable_pose()->set_transl_origin(translOriginName(it.translOrigin));
  if (it.side == Side::Left) fr.mutable_pose()->set_side("left");
  if (it.camera) {
    auto* c = fr.mutable_camera();
    c->set_fx(it.K(0, 0));
    c->set_fy(it.K(1, 1));
    c->set_cx(it.K(0, 2));
    c->set_cy(it.K(1, 2));
    c->set_width(uint32_t(it.width));
    c->set_height(uint32_t(it.height));
    for (int i = 0; i < 9; ++i) c->add_rotation(it.R(i / 3, i % 3));
    for (int i = 0; i < 3; ++i) c->add_translation(it.t[i]);
  }
  if (it.box) {
    for (int i = 0; i < 3; ++i) fr.add_ray_box(it.box->first[i]);
    for (int i = 0; i < 3; ++i) fr.add_ray_box(it.box->second[i]);
  }
  fr.set_size(uint32_t(size));
  return fr;
}

// A call to the job's servers, round-robin from `first`; a busy or draining server is retried on
// the next one with exponential backoff.
template <typename Call>
void withRetry(const std::vector<std::string>& servers, size_t first, const std::string& what,
               Call&& call) {
  for (int attempt = 0;; ++attempt) {
    const size_t si = (first + size_t(attempt)) % servers.size();
    const grpc::Status st = call(si);
    if (st.ok()) return;
    const bool retry = st.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED ||
                       st.error_code() == grpc::StatusCode::UNAVAILABLE;
    if (!retry || attempt >= 60) check(st, what + " on " + servers[si]);
    std::this_thread::sleep_for(
        std::chrono::milliseconds(std::min(2000, 20 << std::min(attempt, 7))));
  }
}

// poses per GetFraming call (and per local step): under any server's max frames
constexpr int kFramingChunk = 256;

// The job's one automatic framing for its frames without a camera (docs/batch.md, "framing"): over
// all of the job's such poses, whatever the shard, so that every shard and every resumed run frames
// alike. Against servers GetFraming computes it, kFramingChunk poses a call, the calls' bounds
// merged; locally the same functions run in process. None for "each" or when every frame has a
// camera.
std::optional<pb::SharedFraming> jobFraming(
    const BatchJob& job, const Avatar* local, FrameCache* cache,
    const std::vector<std::unique_ptr<pb::HandRenderer::Stub>>& stubs, bool quiet) {
  if (job.framing == "each") return std::nullopt;
  std::vector<const BatchItem*> autos;
  for (const BatchItem& it : job.items)
    if (!it.camera) {
      autos.push_back(&it);
      if (job.framing == "first") break;
    }
  if (autos.empty()) return std::nullopt;
  if (!quiet && autos.size() > size_t(kFramingChunk))
    std::fprintf(
        stderr, "hvr batch: framing %zu poses together (\"framing\": \"%s\"; a frame state each)\n",
        autos.size(), job.framing.c_str());
  const pb::Framing mode = job.framing == "first" ? pb::FRAMING_FIRST : pb::FRAMING_UNION;
  std::optional<pb::SharedFraming> all;
  for (size_t b = 0; b < autos.size(); b += size_t(kFramingChunk)) {
    const size_t e = std::min(autos.size(), b + size_t(kFramingChunk));
    const std::string what = "framing of poses " + autos[b]->source + " .. " + autos[e - 1]->source;
    pb::SharedFraming part;
    if (local) {
      std::vector<api::ResolvedFrame> rfs(e - b);
      for (size_t i = b; i < e; ++i)
        check(api::resolveFrame(itemFrame(*autos[i], job.size), pb::RenderOptions{}, job.avatar,
                                *local, api::RequestLimits{kMaxImageSide}, autos[i]->source,
                                nullptr, &rfs[i - b]),
              what);
      bool any = false;
      check(api::sharedFraming(*local, rfs, mode, cache, "poses", &part, &any), what);
    } else {
      pb::GetFramingRequest q;
      q.set_avatar(job.avatar);
      q.set_framing(mode);
      for (size_t i = b; i < e; ++i) *q.add_frames() = itemFrame(*autos[i], job.size);
      withRetry(job.servers, b / size_t(kFramingChunk), "GetFraming (" + what + ")",
                [&](size_t si) {
                  grpc::ClientContext ctx;
                  setDeadline(&ctx, job.deadline);
                  return stubs[si]->GetFraming(&ctx, q, &part);
                });
    }
    if (!all)
      all = part;
    else
      api::mergeFramings(part, &*all);
  }
  return all;
}

}  // namespace

int runBatch(const BatchOptions& o) {
  std::ifstream jf(o.job);
  if (!jf) fail("cannot open job file '", o.job, "'");
  std::stringstream jobText;
  jobText << jf.rdbuf();
  const BatchJob job =
      parseBatchJob(jobText.str(), o.job, std::filesystem::path(o.job).parent_path().string());
  const std::vector<BatchItem>& items = job.items;
  const std::vector<nlohmann::json>& apps = job.appearances;
  const std::vector<std::string>& servers = job.servers;
  const std::string& outDir = job.outDir;
  const pb::Output output = batchOutput(job);
  const bool occupancy =
      std::find(job.layers.begin(), job.layers.end(), "occupancy") != job.layers.end();
  // Shard.
  int shard = o.shard, shards = o.shards;
  if (shards <= 0) {
    const char* ci = std::getenv("JOB_COMPLETION_INDEX");
    const char* cc = std::getenv("JOB_COMPLETION_COUNT");
    shard = ci ? std::atoi(ci) : 0;
    shards = cc ? std::atoi(cc) : 1;
    if (ci && !cc) fail("JOB_COMPLETION_INDEX is set but JOB_COMPLETION_COUNT is not");
  }
  if (shards < 1 || shard < 0 || shard >= shards)
    fail("shard ", shard, "/", shards, " is invalid (expected 0 <= i < n)");
  std::vector<JobFrame> all, mine;
  for (size_t i = 0; i < items.size(); ++i)
    for (size_t ap = 0; ap < apps.size(); ++ap) all.push_back({all.size(), i, 0, ap});
  for (auto& f : all)
    if (int(f.index % size_t(shards)) == shard) mine.push_back(f);
  std::filesystem::create_directories(outDir);
  // Resume: frames whose file exists and matches a manifest line (size + crc32) are complete.
  std::map<std::string, std::pair<uint64_t, uint32_t>> done;
  for (auto& e : std::filesystem::directory_iterator(outDir)) {
    const std::string n = e.path().filename().string();
    if (n.rfind("manifest", 0) != 0 || e.path().extension() != ".jsonl") continue;
    std::ifstream mf(e.path());
    std::string line;
    while (std::getline(mf, line)) {
      try {
        auto j = nlohmann::json::parse(line);
        done[j["file"].get<std::string>()] = {j["bytes"].get<uint64_t>(),
                                              j["crc32"].get<uint32_t>()};
      } catch (...) {  // a line cut by a kill: that frame is redone
      }
    }
  }
  auto complete = [&](const std::string& file) {
    auto it = done.find(file);
    if (it == done.end()) return false;
    std::error_code ec;
    const std::string path = outDir + "/" + file;
    if (std::filesystem::file_size(path, ec) != it->second.first || ec) return false;
    return crcOf(readFileBytes(path)) == it->second.second;
  };
  std::vector<JobFrame> todo;
  for (auto& f : mine) {
    char name[64];
    std::snprintf(name, sizeof name, "frame_%06zu%s", f.index, job.extension().c_str());
    if (!complete(name)) todo.push_back(f);
  }
  const std::string manifest =
      outDir + "/manifest-" + std::to_string(shard) + "-of-" + std::to_string(shards) + ".jsonl";
  std::ofstream mout(manifest, std::ios::app);
  if (!o.quiet)
    std::fprintf(
        stderr,
        "hvr batch: %zu frames in the job, shard %d/%d has %zu, %zu already complete, %zu to "
        "render (%s)\n",
        all.size(), shard, shards, mine.size(), mine.size() - todo.size(), todo.size(),
        servers.empty() ? "local" : ("servers: " + std::to_string(servers.size())).c_str());
  // Renderers.
  std::unique_ptr<Avatar> local;
  std::unique_ptr<FrameCache> cache;
  std::vector<std::unique_ptr<pb::HandRenderer::Stub>> stubs;
  if (servers.empty()) {
    local = std::make_unique<Avatar>(Avatar::load(job.avatar));
    cache = std::make_unique<FrameCache>(4);
  } else {
    for (auto& s : servers) stubs.push_back(stubFor(s));
  }
  const std::optional<pb::SharedFraming> framing =
      todo.empty() ? std::nullopt : jobFraming(job, local.get(), cache.get(), stubs, o.quiet);
  const auto t0 = Clock::now();
  size_t rendered = 0;
  std::optional<Progress> bar;
  if (!o.quiet) bar.emplace("hvr batch: frames", todo.size());
  for (size_t k = 0; k < todo.size(); ++k) {
    if (o.maxFrames >= 0 && int(rendered) >= o.maxFrames) break;
    const JobFrame& f = todo[k];
    RemoteRender rr;
    rr.sampling = job.sampling;
    rr.precision = job.precision;
    rr.samples = job.samples;
    rr.seed = job.seed;
    rr.size = job.size;
    rr.boneOccupancy = occupancy;
    const BatchItem& it = items[f.pose];
    pb::RenderRequest q;
    q.set_avatar(job.avatar);
    *q.mutable_frame() = itemFrame(it, job.size);
    if (framing) api::applyFraming(*framing, q.mutable_frame());
    *q.mutable_options() = makeOptions(rr);
    *q.mutable_options()->mutable_output() = output;
    fillEdit(apps[f.appearance], q.mutable_options()->mutable_edit());
    std::vector<uint8_t> bytes;
    if (!stubs.empty()) {
      // Client-side round-robin (offset by the shard).
      withRetry(servers, k + size_t(shard), "Render of frame " + std::to_string(f.index),
                [&](size_t si) {
                  grpc::ClientContext ctx;
                  setDeadline(&ctx, job.deadline);
                  auto rd = stubs[si]->Render(&ctx, q);
                  auto frames = receive(rd.get());
                  grpc::Status st = rd->Finish();
                  if (st.ok()) bytes = std::move(frames.at(0).bytes);
                  return st;
                });
    } else {
      // The request a server would get, resolved and rendered by the server's own path.
      api::ResolvedFrame rf;
      check(api::resolveFrame(q.frame(), q.options(), q.avatar(), *local,
                              api::RequestLimits{kMaxImageSide}, "frame " + std::to_string(f.index),
                              nullptr, &rf),
            "frame " + std::to_string(f.index));
      const NeuralFrame out = api::renderFrame(*local, rf, cache.get());
      std::vector<std::string> chans;
      bytes = api::encodeOutput(out.image, output, &chans);
    }
    char name[64];
    std::snprintf(name, sizeof name, "frame_%06zu%s", f.index, job.extension().c_str());
    writeFileAtomic(outDir + "/" + name, bytes.data(), bytes.size());
    if (job.pngPreview) writePngBeside(outDir + "/" + name);
    nlohmann::json line = {{"file", name},
                           {"frame", f.index},
                           {"bytes", bytes.size()},
                           {"crc32", crcOf(bytes)},
                           {"pose", it.pose},
                           {"camera", it.cam},
                           {"appearance", f.appearance},
                           {"shard", shard},
                           {"shards", shards}};
    line["source"] = it.source;
    line["side"] = sideName(it.side);
    mout << line.dump() << "\n";
    mout.flush();
    ++rendered;
    if (bar) {
      const double s = std::chrono::duration<double>(Clock::now() - t0).count();
      char fps[32];
      std::snprintf(fps, sizeof fps, "%.2f fps", double(rendered) / std::max(s, 1e-9));
      bar->update(k + 1, fps);
    }
  }
  if (bar) bar->finish();
  if (!o.quiet)
    std::fprintf(stderr, "hvr batch: rendered %zu frames -> %s (manifest %s)\n", rendered,
                 outDir.c_str(), manifest.c_str());
  return 0;
}

}  // namespace hvr::client
