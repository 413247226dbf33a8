#include "server/service.h"

#include <tbb/task_arena.h>

#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <filesystem>
#include <thread>

#include <nlohmann/json.hpp>

#include "core/error.h"
#include "core/frame_state.h"
#include "proto/edit.h"

namespace hvr::server {

using grpc::Status;
using grpc::StatusCode;
namespace pb = hvr::v1;
using Clock = std::chrono::steady_clock;

namespace {
double msSince(Clock::time_point t) { return std::chrono::duration<double, std::milli>(Clock::now() - t).count(); }
const std::string kSuffix = ".avatar.safetensors";
using api::finiteAll;
using api::fmtRange;
}  // namespace

// ---------------------------------------------------------------------------------------------
AvatarRegistry::Report AvatarRegistry::reload(const std::string& dir) {
  Report rep;
  std::map<std::string, std::shared_ptr<const Avatar>> next;
  {
    std::shared_lock lock(mu_);
    next = avatars_;
  }
  std::map<std::string, bool> seen;
  std::error_code ec;
  if (!dir.empty() && std::filesystem::is_directory(dir, ec)) {
    for (auto& e : std::filesystem::directory_iterator(dir, ec)) {
      const std::string file = e.path().filename().string();
      if (file.size() <= kSuffix.size() || file.substr(file.size() - kSuffix.size()) != kSuffix) continue;
      const std::string name = file.substr(0, file.size() - kSuffix.size());
      seen[name] = true;
      try {
        auto a = std::make_shared<Avatar>(Avatar::load(e.path().string()));
        a->cfg.name = name;
        next[name] = a;
        rep.loaded.push_back(name);
      } catch (const std::exception& ex) {
        rep.refused.push_back(file + ": " + ex.what());  // the previous avatar of that name keeps serving
      }
    }
  }
  std::unique_lock lock(mu_);
  for (auto& n : fromDir_)
    if (!seen.count(n)) next.erase(n);  // the file was removed
  fromDir_.clear();
  for (auto& [n, v] : seen) fromDir_.insert(n);
  avatars_.swap(next);
  return rep;
}

void AvatarRegistry::add(const std::string& name, std::shared_ptr<const Avatar> a) {
  std::unique_lock lock(mu_);
  avatars_[name] = std::move(a);
}

std::shared_ptr<const Avatar> AvatarRegistry::get(const std::string& name) const {
  std::shared_lock lock(mu_);
  auto it = avatars_.find(name);
  return it == avatars_.end() ? nullptr : it->second;
}

std::vector<std::string> AvatarRegistry::names() const {
  std::shared_lock lock(mu_);
  std::vector<std::string> n;
  for (auto& [k, v] : avatars_) n.push_back(k);
  return n;
}

// ---------------------------------------------------------------------------------------------
std::vector<uint8_t> encodeOutput(const Image& src, const pb::Output& out, std::vector<std::string>* channels) {
  Image img;
  img.width = src.width;
  img.height = src.height;
  img.attributes = src.attributes;
  img.hasCamera = src.hasCamera;
  img.worldToCamera = src.worldToCamera;
  img.worldToNDC = src.worldToNDC;
  auto wanted = [&](const std::string& name) {
    if (out.layers_size() == 0) return true;
    for (const std::string& l : out.layers()) {
      if (l == "rgba" && (name == "R" || name == "G" || name == "B" || name == "A")) return true;
      if (l == "albedo" && name.rfind("albedo.", 0) == 0) return true;
      if (l == "illum" && name.rfind("illum.", 0) == 0) return true;
      if (l == "depth" && name == "Z") return true;
      if (l == "normal" && name.rfind("N.", 0) == 0) return true;
      if (l == "occupancy" && name.rfind("occ.", 0) == 0) return true;
    }
    return false;
  };
  for (const Channel& c : src.channels)
    if (wanted(c.name)) {
      img.channels.push_back(c);
      if (out.half() && img.channels.back().type == PixelType::Float && c.name != "Z") img.channels.back().type = PixelType::Half;
      channels->push_back(c.name);
    }
  if (out.encoding() == pb::ENCODING_PNG) {
    std::string tmp = (std::filesystem::temp_directory_path() / ("hvr-png-" + std::to_string(std::hash<std::thread::id>{}(std::this_thread::get_id())) +
                                                                  "-" + std::to_string(Clock::now().time_since_epoch().count()) + ".png"))
                          .string();
    writePng(tmp, src);
    auto b = readFileBytes(tmp);
    std::filesystem::remove(tmp);
    channels->assign({"R", "G", "B", "A"});
    return b;
  }
  ExrCompression c = ExrCompression::Piz;
  if (out.encoding() == pb::ENCODING_EXR_ZIP) c = ExrCompression::Zip;
  if (out.encoding() == pb::ENCODING_EXR_NONE) c = ExrCompression::None;
  if (out.encoding() == pb::ENCODING_EXR_DWAA) c = ExrCompression::Dwaa;
  return encodeExr(img, c);
}

// ---------------------------------------------------------------------------------------------
struct HandRendererService::Admission {
  std::atomic<int>* n;
  ~Admission() { --*n; }
};

HandRendererService::HandRendererService(ServerOptions opt, std::shared_ptr<AvatarRegistry> reg)
    : opt_(std::move(opt)), reg_(std::move(reg)), cache_(opt_.frameCache) {}

Status HandRendererService::admit(std::unique_ptr<Admission>* a) {
  if (draining_) return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
  int cur = ++inflight_;
  if (cur > opt_.maxConcurrent) {
    --inflight_;
    return Status(StatusCode::RESOURCE_EXHAUSTED, "server busy: " + std::to_string(opt_.maxConcurrent) +
                                                      " renders in flight (max concurrent renders); retry later");
  }
  a->reset(new Admission{&inflight_});  // constructed in place: its destructor releases the slot once
  return Status::OK;
}

void HandRendererService::log(const std::string& rpc, const std::string& avatar, const std::string& detail, double ms, int64_t samples,
                              const Status& s) {
  if (opt_.quiet) return;
  std::fprintf(stderr, "hvr-server: id=%llu rpc=%s avatar=%s %s ms=%.1f samples=%lld status=%d%s%s\n",
               (unsigned long long)++requestId_, rpc.c_str(), avatar.c_str(), detail.c_str(), ms, (long long)samples,
               int(s.error_code()), s.ok() ? "" : " error=", s.ok() ? "" : s.error_message().c_str());
}

Status HandRendererService::resolve(const pb::Frame& f, const pb::RenderOptions& o, const std::string& avatarName, const Avatar& av,
                                    const std::string& field, ResolvedFrame* rf) {
  const pb::Pose& p = f.pose();
  if (p.hand_pose_size() != 45)
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.hand_pose has " + std::to_string(p.hand_pose_size()) + " values, expected 45");
  if (p.global_orient_size() != 0 && p.global_orient_size() != 3)
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.global_orient has " + std::to_string(p.global_orient_size()) + " values, expected 3");
  if (p.transl_size() != 0 && p.transl_size() != 3)
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.transl has " + std::to_string(p.transl_size()) + " values, expected 3");
  for (int i = 0; i < 45; ++i)
    if (!std::isfinite(p.hand_pose(i)) || std::abs(p.hand_pose(i)) > 100)
      return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.hand_pose[" + std::to_string(i) + "] is " + std::to_string(p.hand_pose(i)) +
                                                      ", expected a finite angle in radians (|x| <= 100)");
  if (!finiteAll(p.global_orient()) || !finiteAll(p.transl()))
    return Status(StatusCode::INVALID_ARGUMENT, field + ".pose.global_orient and .transl must be finite");
  for (int i = 0; i < 45; ++i) rf->input.pose45[i] = p.hand_pose(i);
  if (p.global_orient_size() == 3) rf->input.root = Vec3f(p.global_orient(0), p.global_orient(1), p.global_orient(2));
  rf->input.seed = o.seed();
  NeuralRenderParams& np = rf->params;
  np.sampling = o.sampling() == pb::SAMPLING_FAST ? Sampling::Fast : Sampling::Reference;
  if (o.samples() != 0 && (o.samples() < 2 || o.samples() > 1024))
    return Status(StatusCode::INVALID_ARGUMENT, fmtRange("options.samples", o.samples(), 2, 1024));
  if (o.samples()) np.fastSamples = int(o.samples());
  switch (o.precision()) {
    case pb::PRECISION_AUTO: np.precision = PrecisionRequest::Auto; break;
    case pb::PRECISION_F32: np.precision = PrecisionRequest::F32; break;
    case pb::PRECISION_BF16: np.precision = PrecisionRequest::BF16; break;
    default:
      return Status(StatusCode::INVALID_ARGUMENT, "options.precision is " + std::to_string(int(o.precision())) +
                                                      ", expected PRECISION_AUTO (0), PRECISION_F32 (1) or PRECISION_BF16 (2)");
  }
  if (np.sampling == Sampling::Reference && np.precision == PrecisionRequest::BF16)
    return Status(StatusCode::INVALID_ARGUMENT, "options.precision is PRECISION_BF16 but reference sampling always runs f32; use SAMPLING_FAST or PRECISION_AUTO");
  np.perBoneOccupancy = o.bone_occupancy();
  if (o.has_edit()) {
    std::string e = api::validateEdit(o.edit(), "options.edit");
    if (!e.empty()) return Status(StatusCode::INVALID_ARGUMENT, e);
    np.edit = api::toRenderEdit(o.edit());
  } else if (!o.appearance_id().empty()) {
    std::lock_guard<std::mutex> lock(appMu_);
    auto it = apps_.find(o.appearance_id());
    if (it == apps_.end()) return Status(StatusCode::NOT_FOUND, "appearance '" + o.appearance_id() + "' not found");
    if (it->second.avatar() != avatarName)
      return Status(StatusCode::INVALID_ARGUMENT, "options.appearance_id '" + o.appearance_id() + "' belongs to avatar '" + it->second.avatar() + "'");
    np.edit = api::toRenderEdit(it->second.edit());
  }
  if (o.output().chunk_bytes() > (3u << 20))
    return Status(StatusCode::INVALID_ARGUMENT, fmtRange("options.output.chunk_bytes", o.output().chunk_bytes(), 0, 3 << 20));
  for (const std::string& l : o.output().layers())
    if (l != "rgba" && l != "albedo" && l != "illum" && l != "depth" && l != "normal" && l != "occupancy")
      return Status(StatusCode::INVALID_ARGUMENT, "options.output.layers has '" + l + "', allowed rgba, albedo, illum, depth, normal, occupancy");
  if (f.has_camera()) {
    const pb::Camera& c = f.camera();
    if (c.width() == 0 || c.height() == 0)
      return Status(StatusCode::INVALID_ARGUMENT, field + ".camera.width/height are " + std::to_string(c.width()) + "x" + std::to_string(c.height()) +
                                                      ", allowed 1 .. " + std::to_string(opt_.maxImageSide));
    if (int64_t(c.width()) > opt_.maxImageSide || int64_t(c.height()) > opt_.maxImageSide)
      return Status(StatusCode::RESOURCE_EXHAUSTED, field + ".camera is " + std::to_string(c.width()) + "x" + std::to_string(c.height()) +
                                                        ", larger than the server's max image side " + std::to_string(opt_.maxImageSide));
    if (!(c.fx() > 0) || !(c.fy() > 0) || !std::isfinite(c.fx()) || !std::isfinite(c.fy()) || !std::isfinite(c.cx()) || !std::isfinite(c.cy()))
      return Status(StatusCode::INVALID_ARGUMENT, field + ".camera: fx, fy must be finite and > 0, cx, cy finite");
    if ((c.rotation_size() != 0 && c.rotation_size() != 9) || (c.translation_size() != 0 && c.translation_size() != 3))
      return Status(StatusCode::INVALID_ARGUMENT, field + ".camera.rotation needs 9 values and .translation 3 (or none)");
    if (!finiteAll(c.rotation()) || !finiteAll(c.translation())) return Status(StatusCode::INVALID_ARGUMENT, field + ".camera values must be finite");
    np.cam.K << c.fx(), 0, c.cx(), 0, c.fy(), c.cy(), 0, 0, 1;
    np.cam.width = int(c.width());
    np.cam.height = int(c.height());
    if (c.rotation_size() == 9)
      for (int i = 0; i < 9; ++i) np.cam.R(i / 3, i % 3) = c.rotation(i);
    Mat3f R = np.cam.R;
    if ((R * R.transpose() - Mat3f::Identity()).cwiseAbs().maxCoeff() > 1e-3f || R.determinant() < 0)
      return Status(StatusCode::INVALID_ARGUMENT, field + ".camera.rotation is not a rotation matrix");
    if (c.translation_size() == 3) np.cam.T = Vec3f(c.translation(0), c.translation(1), c.translation(2)) * av.cfg.scale;
    if (p.transl_size() == 3) np.Th = Vec3f(p.transl(0), p.transl(1), p.transl(2)) * av.cfg.scale;
    rf->autoFrame = false;
    if (f.ray_box_size() != 0) {
      if (f.ray_box_size() != 6 || !finiteAll(f.ray_box()))
        return Status(StatusCode::INVALID_ARGUMENT, field + ".ray_box has " + std::to_string(f.ray_box_size()) + " values, expected 6 finite (min xyz, max xyz)");
      const Vec3f lo(f.ray_box(0), f.ray_box(1), f.ray_box(2)), hi(f.ray_box(3), f.ray_box(4), f.ray_box(5));
      if (!(lo.array() < hi.array()).all()) return Status(StatusCode::INVALID_ARGUMENT, field + ".ray_box min must be below max on every axis");
      np.rayBox = std::make_pair(Vec3f(lo * av.cfg.scale), Vec3f(hi * av.cfg.scale));
    }
  } else {
    rf->size = f.size() ? int(f.size()) : 256;
    if (rf->size > opt_.maxImageSide)
      return Status(StatusCode::RESOURCE_EXHAUSTED, field + ".size is " + std::to_string(rf->size) + ", larger than the server's max image side " +
                                                        std::to_string(opt_.maxImageSide));
    if (rf->size < 8) return Status(StatusCode::INVALID_ARGUMENT, fmtRange((field + ".size").c_str(), rf->size, 8, opt_.maxImageSide));
    rf->distance = f.distance() == 0 ? 0.5f : f.distance();
    if (!(rf->distance >= 0.05f && rf->distance <= 100.f)) return Status(StatusCode::INVALID_ARGUMENT, fmtRange((field + ".distance").c_str(), rf->distance, 0.05, 100));
  }
  return Status::OK;
}

Status HandRendererService::renderFrame(grpc::ServerContext* ctx, const Avatar& av, const ResolvedFrame& rfIn, const pb::RenderOptions& o,
                                        uint32_t index, pb::FrameHeader* h, std::vector<uint8_t>* bytes) {
  ResolvedFrame rf = rfIn;
  auto t0 = Clock::now();
  std::shared_ptr<const FrameState> fs;
  try {
    fs = cache_.get(av, rf.input);
  } catch (const std::exception& e) {
    return Status(StatusCode::INVALID_ARGUMENT, std::string("pose: ") + e.what());
  }
  const double frameMs = msSince(t0);
  if (rf.autoFrame) {
    try {
      autoFrame(*fs, rf.size, rf.distance * av.cfg.scale, &rf.params.cam, &rf.params.Th);
    } catch (const std::exception& e) {
      return Status(StatusCode::INVALID_ARGUMENT, std::string("frame: ") + e.what());
    }
  }
  const auto deadline = ctx->deadline();
  const bool hasDeadline = deadline != std::chrono::system_clock::time_point::max();
  const auto softDeadline = std::chrono::system_clock::now() + std::chrono::milliseconds(int64_t(opt_.defaultDeadlineS * 1000));
  rf.params.cancelled = [ctx, deadline, hasDeadline, softDeadline] {
    const auto now = std::chrono::system_clock::now();
    return ctx->IsCancelled() || (hasDeadline && now > deadline) || now > softDeadline;
  };
  NeuralFrame fr;
  t0 = Clock::now();
  try {
    tbb::task_arena arena(opt_.threadsPerRender > 0 ? opt_.threadsPerRender : tbb::task_arena::automatic);
    arena.execute([&] { fr = renderNeural(av, *fs, rf.params); });
  } catch (const std::exception& e) {
    return Status(StatusCode::INVALID_ARGUMENT, std::string("render: ") + e.what());
  }
  if (fr.stats.cancelled) {
    if (ctx->IsCancelled()) return Status(StatusCode::CANCELLED, "render cancelled by the client");
    return Status(StatusCode::DEADLINE_EXCEEDED, "render stopped at the deadline");
  }
  const double renderMs = msSince(t0);
  fr.image.attributes["avatar"] = av.cfg.name;
  fr.image.attributes["sampling"] = rf.params.sampling == Sampling::Fast ? "fast" : "reference";
  fr.image.attributes["seed"] = std::to_string(rf.input.seed);
  {
    nlohmann::json pose = {{"hand_pose", std::vector<float>(rf.input.pose45.data(), rf.input.pose45.data() + 45)},
                           {"global_orient", {rf.input.root.x(), rf.input.root.y(), rf.input.root.z()}},
                           {"Th_dm", {rf.params.Th.x(), rf.params.Th.y(), rf.params.Th.z()}}};
    fr.image.attributes["pose"] = pose.dump();
    const RenderEdit& e = rf.params.edit;
    nlohmann::json edit = {{"light_scale", e.lightScale}, {"albedo_clamp", e.albedoClamp}, {"shadow_mask", e.shadowMask}};
    if (e.albedoShift) edit["albedo_shift"] = {e.albedoShift->x(), e.albedoShift->y(), e.albedoShift->z()};
    if (e.albedoTargetMean) edit["albedo_target_mean"] = {e.albedoTargetMean->x(), e.albedoTargetMean->y(), e.albedoTargetMean->z()};
    if (!o.appearance_id().empty()) edit["appearance_id"] = o.appearance_id();
    fr.image.attributes["edit"] = edit.dump();
  }
  std::vector<std::string> chans;
  *bytes = encodeOutput(fr.image, o.output(), &chans);
  h->set_index(index);
  h->set_width(uint32_t(fr.image.width));
  h->set_height(uint32_t(fr.image.height));
  for (auto& c : chans) h->add_channels(c);
  h->set_encoding(pb::Encoding_Name(o.output().encoding()));
  h->set_encoded_bytes(bytes->size());
  h->set_frame_state_ms(frameMs);
  h->set_render_ms(renderMs);
  h->set_samples(fr.stats.samples);
  h->set_pair_evaluations(fr.stats.pairEvals);
  h->set_shaded_samples(fr.stats.shaded);
  return Status::OK;
}

template <typename W>
bool HandRendererService::stream(W* w, const pb::FrameHeader& h, const std::vector<uint8_t>& bytes, uint32_t chunk) {
  if (chunk == 0) chunk = 1u << 20;
  size_t off = 0;
  bool first = true;
  do {
    pb::FrameChunk c;
    if (first) *c.mutable_header() = h;
    first = false;
    const size_t n = std::min<size_t>(chunk, bytes.size() - off);
    c.set_index(h.index());
    c.set_offset(off);
    c.set_data(bytes.data() + off, n);
    off += n;
    c.set_last(off >= bytes.size());
    if (!w->Write(c)) return false;
  } while (off < bytes.size());
  return true;
}

Status HandRendererService::ListAvatars(grpc::ServerContext* ctx, const pb::ListAvatarsRequest*, pb::ListAvatarsResponse* r) {
  for (auto& n : reg_->names()) {
    pb::GetAvatarRequest q;
    q.set_name(n);
    GetAvatar(ctx, &q, r->add_avatars());
  }
  return Status::OK;
}

Status HandRendererService::GetAvatar(grpc::ServerContext*, const pb::GetAvatarRequest* q, pb::AvatarInfo* info) {
  auto a = reg_->get(q->name());
  if (!a) return Status(StatusCode::NOT_FOUND, "avatar '" + q->name() + "' not found");
  info->set_name(q->name());
  info->set_side(sideName(a->cfg.side));
  info->set_vertices(uint32_t(a->numVertices()));
  info->set_joints(21);
  info->set_source(a->source.meta("source"));
  for (const char* o : {"rgba", "albedo", "illum", "depth", "normal", "occupancy"}) info->add_outputs(o);
  try {
    auto fs = cache_.get(*a, FrameInput{});  // the rest pose, built once per avatar
    NeuralCamera cam;
    Vec3f th;
    autoFrame(*fs, 256, 0.5f * a->cfg.scale, &cam, &th);
    auto* c = info->mutable_default_camera();
    c->set_fx(cam.K(0, 0));
    c->set_fy(cam.K(1, 1));
    c->set_cx(cam.K(0, 2));
    c->set_cy(cam.K(1, 2));
    c->set_width(256);
    c->set_height(256);
  } catch (const std::exception&) {
  }
  return Status::OK;
}

Status HandRendererService::Render(grpc::ServerContext* ctx, const pb::RenderRequest* q, grpc::ServerWriter<pb::FrameChunk>* w) {
  auto t0 = Clock::now();
  auto finish = [&](const Status& s, int64_t samples, const std::string& detail) {
    log("Render", q->avatar(), detail, msSince(t0), samples, s);
    return s;
  };
  auto av = reg_->get(q->avatar());
  if (!av) return finish(Status(StatusCode::NOT_FOUND, "avatar '" + q->avatar() + "' not found"), 0, "");
  ResolvedFrame rf;
  Status s = resolve(q->frame(), q->options(), q->avatar(), *av, "frame", &rf);
  if (!s.ok()) return finish(s, 0, "");
  std::unique_ptr<Admission> adm;
  if (s = admit(&adm); !s.ok()) return finish(s, 0, "");
  pb::FrameHeader h;
  std::vector<uint8_t> bytes;
  s = renderFrame(ctx, *av, rf, q->options(), 0, &h, &bytes);
  const std::string detail = "size=" + std::to_string(h.width()) + "x" + std::to_string(h.height()) +
                             " sampling=" + (rf.params.sampling == Sampling::Fast ? "fast" : "reference");
  if (!s.ok()) return finish(s, 0, detail);
  if (!stream(w, h, bytes, q->options().output().chunk_bytes())) return finish(Status(StatusCode::CANCELLED, "client went away"), h.samples(), detail);
  return finish(Status::OK, h.samples(), detail);
}

Status HandRendererService::RenderSequence(grpc::ServerContext* ctx, const pb::RenderSequenceRequest* q, grpc::ServerWriter<pb::FrameChunk>* w) {
  auto t0 = Clock::now();
  int64_t samples = 0;
  auto finish = [&](const Status& s) {
    log("RenderSequence", q->avatar(), "frames=" + std::to_string(q->frames_size()), msSince(t0), samples, s);
    return s;
  };
  auto av = reg_->get(q->avatar());
  if (!av) return finish(Status(StatusCode::NOT_FOUND, "avatar '" + q->avatar() + "' not found"));
  if (q->frames_size() == 0) return finish(Status(StatusCode::INVALID_ARGUMENT, "frames is empty, expected 1 .. " + std::to_string(opt_.maxFrames) + " frames"));
  if (q->frames_size() > opt_.maxFrames)
    return finish(Status(StatusCode::RESOURCE_EXHAUSTED, "frames has " + std::to_string(q->frames_size()) + " entries, more than the server's max frames per sequence " +
                                                            std::to_string(opt_.maxFrames)));
  std::vector<ResolvedFrame> rfs(size_t(q->frames_size()));
  for (int i = 0; i < q->frames_size(); ++i) {
    Status s = resolve(q->frames(i), q->options(), q->avatar(), *av, "frames[" + std::to_string(i) + "]", &rfs[size_t(i)]);
    if (!s.ok()) return finish(s);
  }
  std::unique_ptr<Admission> adm;
  if (Status s = admit(&adm); !s.ok()) return finish(s);
  for (int i = 0; i < q->frames_size(); ++i) {
    pb::FrameHeader h;
    std::vector<uint8_t> bytes;
    Status s = renderFrame(ctx, *av, rfs[size_t(i)], q->options(), uint32_t(i), &h, &bytes);
    if (!s.ok()) return finish(s);
    samples += h.samples();
    if (!stream(w, h, bytes, q->options().output().chunk_bytes())) return finish(Status(StatusCode::CANCELLED, "client went away"));
  }
  return finish(Status::OK);
}

Status HandRendererService::RenderLive(grpc::ServerContext* ctx, grpc::ServerReaderWriter<pb::FrameChunk, pb::LiveRequest>* rw) {
  auto t0 = Clock::now();
  pb::LiveRequest first;
  if (!rw->Read(&first)) return Status(StatusCode::INVALID_ARGUMENT, "RenderLive: the stream ended before the first pose");
  const pb::RenderRequest base = first.render();
  auto av = reg_->get(base.avatar());
  if (!av) return Status(StatusCode::NOT_FOUND, "avatar '" + base.avatar() + "' not found");
  const uint32_t previewScale = first.preview_scale();
  if (previewScale > 8)
    return Status(StatusCode::INVALID_ARGUMENT, fmtRange("preview_scale", previewScale, 0, 8));
  std::unique_ptr<Admission> adm;
  if (Status s = admit(&adm); !s.ok()) return s;
  // Reader: keeps only the newest pose; the ids it overwrote are reported as skipped.
  std::mutex mu;
  std::condition_variable cv;
  bool have = true, done = false;
  pb::LiveRequest latest = first;
  std::vector<uint64_t> skipped;
  std::thread reader([&] {
    pb::LiveRequest r;
    while (rw->Read(&r)) {
      std::lock_guard<std::mutex> lock(mu);
      if (have) skipped.push_back(latest.pose_id());
      latest = r;
      have = true;
      cv.notify_one();
    }
    std::lock_guard<std::mutex> lock(mu);
    done = true;
    cv.notify_one();
  });
  Status result = Status::OK;
  uint32_t index = 0;
  int64_t samples = 0;
  while (true) {
    pb::LiveRequest cur;
    std::vector<uint64_t> sk;
    {
      std::unique_lock<std::mutex> lock(mu);
      cv.wait(lock, [&] { return have || done || ctx->IsCancelled(); });
      if (!have) break;
      cur = latest;
      have = false;
      sk.swap(skipped);
    }
    const pb::Frame& fr = cur.render().has_frame() ? cur.render().frame() : base.frame();
    ResolvedFrame rf;
    Status s = resolve(fr, base.options(), base.avatar(), *av, "render.frame", &rf);
    if (!s.ok()) { result = s; break; }
    // Renders one frame of this pose and streams it with the pose id and the poses skipped before it.
    auto send = [&](const ResolvedFrame& f, bool preview) -> Status {
      pb::FrameHeader h;
      std::vector<uint8_t> bytes;
      if (Status e = renderFrame(ctx, *av, f, base.options(), index++, &h, &bytes); !e.ok()) return e;
      h.set_pose_id(cur.pose_id());
      h.set_preview(preview);
      for (uint64_t id : sk) h.add_skipped_pose_ids(id);
      samples += h.samples();
      if (!stream(rw, h, bytes, base.options().output().chunk_bytes())) return Status(StatusCode::CANCELLED, "client went away");
      return Status::OK;
    };
    if (previewScale > 1) {
      // The cheap frame first (the pose's frame state is cached for the full one).
      ResolvedFrame pv = rf;
      const int ps = int(previewScale);
      if (pv.autoFrame) pv.size = std::max(8, (pv.size + ps - 1) / ps);
      else {
        NeuralCamera& c = pv.params.cam;
        c.K(0, 0) /= float(ps);
        c.K(1, 1) /= float(ps);
        c.K(0, 2) = (c.K(0, 2) + 0.5f) / float(ps) - 0.5f;  // pixel centres stay on the same rays
        c.K(1, 2) = (c.K(1, 2) + 0.5f) / float(ps) - 0.5f;
        c.width = std::max(1, (c.width + ps - 1) / ps);
        c.height = std::max(1, (c.height + ps - 1) / ps);
      }
      if (Status e = send(pv, true); !e.ok()) { result = e; break; }
      sk.clear();  // reported with the preview
      bool newer = false;
      {
        std::lock_guard<std::mutex> lock(mu);
        newer = have;
      }
      if (newer) continue;  // the newest pose's preview comes before this one's full frame
    }
    if (Status e = send(rf, false); !e.ok()) { result = e; break; }
  }
  if (!result.ok()) ctx->TryCancel();
  reader.join();
  log("RenderLive", base.avatar(), "frames=" + std::to_string(index), msSince(t0), samples, result);
  return result;
}

Status HandRendererService::CreateAppearance(grpc::ServerContext*, const pb::CreateAppearanceRequest* q, pb::Appearance* a) {
  if (!reg_->get(q->avatar())) return Status(StatusCode::NOT_FOUND, "avatar '" + q->avatar() + "' not found");
  std::string e = api::validateEdit(q->edit(), "edit");
  if (!e.empty()) return Status(StatusCode::INVALID_ARGUMENT, e);
  std::lock_guard<std::mutex> lock(appMu_);
  char id[32];
  std::snprintf(id, sizeof id, "app-%06llu", (unsigned long long)nextApp_++);
  a->set_id(id);
  a->set_avatar(q->avatar());
  *a->mutable_edit() = q->edit();
  apps_[id] = *a;
  return Status::OK;
}

Status HandRendererService::GetAppearance(grpc::ServerContext*, const pb::GetAppearanceRequest* q, pb::Appearance* a) {
  std::lock_guard<std::mutex> lock(appMu_);
  auto it = apps_.find(q->id());
  if (it == apps_.end()) return Status(StatusCode::NOT_FOUND, "appearance '" + q->id() + "' not found");
  *a = it->second;
  return Status::OK;
}

Status HandRendererService::ListAppearances(grpc::ServerContext*, const pb::ListAppearancesRequest* q, pb::ListAppearancesResponse* r) {
  std::lock_guard<std::mutex> lock(appMu_);
  for (auto& [id, a] : apps_)
    if (q->avatar().empty() || a.avatar() == q->avatar()) *r->add_appearances() = a;
  return Status::OK;
}

Status HandRendererService::DeleteAppearance(grpc::ServerContext*, const pb::DeleteAppearanceRequest* q, pb::DeleteAppearanceResponse*) {
  std::lock_guard<std::mutex> lock(appMu_);
  if (!apps_.erase(q->id())) return Status(StatusCode::NOT_FOUND, "appearance '" + q->id() + "' not found");
  return Status::OK;
}

}  // namespace hvr::server
