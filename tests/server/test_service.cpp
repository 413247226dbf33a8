// Why one file of ~1,300 lines: every test here drives one in-process server (the fixture at the
// top) through its RPCs, and they share that fixture and its helpers; the suites are grouped by
// RPC. In-process tests of hvr-server's service: every RPC and error code, deadline, cancellation,
// admission, a > 4 MiB frame in chunks, reload of a broken avatar file.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <grpcpp/grpcpp.h>
#include <tbb/global_control.h>
#include "kernels/gemm.h"

#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <thread>

#include <Imath/half.h>
#include "core/base/error.h"
#include "core/image/image_io.h"
#include "core/render/mesh_export.h"
#include "proto/edit.h"
#include "proto/request.h"
#include "server/service.h"

using namespace hvr;
namespace pb = hvr::v1;

namespace {

// HVR_TEST_SERIAL=1 (tools/sanitize.sh tsan): TBB runs every parallel loop on the calling thread.
// TSan cannot see libtbb's own synchronisation (libtbb is not instrumented), so with TBB workers it
// reports the renderer's per-thread scratch buffers as races; serial, what it checks is the
// server's own concurrency (gRPC handler threads, admission queue, watchdog, RenderLive's reader,
// the stores).
const std::unique_ptr<tbb::global_control> kSerialTbb =
    std::getenv("HVR_TEST_SERIAL")
        ? std::make_unique<tbb::global_control>(tbb::global_control::max_allowed_parallelism, 1)
        : nullptr;

// HVR_TEST_TIME_SCALE=N (tools/sanitize.sh tsan): every client deadline and the idle timeout below
// are N times longer, for builds whose renders are that much slower (TSan: ~60x). A deadline a
// render must miss (0.15 s for a 96x96 reference frame) still is missed: that render slows down as
// much.
double timeScale() {
  static const double s = [] {
    const char* e = std::getenv("HVR_TEST_TIME_SCALE");
    return e ? std::max(1.0, std::atof(e)) : 1.0;
  }();
  return s;
}
std::chrono::system_clock::time_point deadlineAfter(double seconds) {
  return std::chrono::system_clock::now() +
         std::chrono::milliseconds(int64_t(seconds * timeScale() * 1000));
}

std::string fixtureAvatar() {
  return std::string(HVR_BINARY_DIR) + "/fixtures/avatar/avatar.safetensors";
}

struct Server {
  std::string dir;
  std::unique_ptr<server::HandRendererService> service;
  std::unique_ptr<grpc::Server> grpc;
  std::unique_ptr<pb::HandRenderer::Stub> stub;
  explicit Server(
      server::ServerOptions opt,
      std::shared_ptr<grpc::ServerCredentials> serverCreds = grpc::InsecureServerCredentials(),
      std::shared_ptr<grpc::ChannelCredentials> channelCreds = grpc::InsecureChannelCredentials(),
      std::shared_ptr<const server::TokenStore> tokens = nullptr) {
    dir = (std::filesystem::temp_directory_path() /
           ("hvr-svc-" + std::to_string(::getpid()) + "-" + std::to_string(counter()++)))
              .string();
    std::filesystem::create_directories(dir);
    std::filesystem::copy_file(fixtureAvatar(), dir + "/synth.avatar.safetensors",
                               std::filesystem::copy_options::overwrite_existing);
    opt.avatarsDir = dir;
    opt.quiet = true;
    opt.queueTimeoutS *= timeScale();  // the server's own waits, scaled as the client deadlines are
    opt.defaultDeadlineS *= timeScale();
    auto reg = std::make_shared<server::AvatarRegistry>();
    auto rep = reg->reload(dir);
    EXPECT_EQ(rep.loaded.size(), 1u);
    service = std::make_unique<server::HandRendererService>(opt, reg, tokens);
    grpc::ServerBuilder b;
    b.AddListeningPort("127.0.0.1:0", serverCreds, &port);
    b.RegisterService(service.get());
    grpc = b.BuildAndStart();
    stub = connect(channelCreds);
  }
  std::unique_ptr<pb::HandRenderer::Stub> connect(std::shared_ptr<grpc::ChannelCredentials> creds,
                                                  const std::string& host = "127.0.0.1") {
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(8 << 20);
    return pb::HandRenderer::NewStub(
        grpc::CreateCustomChannel(host + ":" + std::to_string(port), creds, args));
  }
  int port = 0;
  ~Server() {
    grpc->Shutdown();
    std::filesystem::remove_all(dir);
  }
  static int& counter() {
    static int c = 0;
    return c;
  }
};

pb::RenderRequest request(int size = 24) {
  pb::RenderRequest q;
  q.set_avatar("synth");
  for (int i = 0; i < 45; ++i)
    q.mutable_frame()->mutable_pose()->add_hand_pose(0.05f * float(i % 5));
  for (float v : {0.1f, 1.5f, 0.1f}) q.mutable_frame()->mutable_pose()->add_global_orient(v);
  q.mutable_frame()->set_size(uint32_t(size));
  q.mutable_options()->set_seed(3);
  q.mutable_options()->mutable_output()->set_encoding(pb::ENCODING_EXR_ZIP);
  return q;
}

struct Got {
  grpc::Status status;
  std::vector<std::vector<uint8_t>> frames;
  std::vector<pb::FrameHeader> headers;
  int chunks = 0;
};

template <typename R>
Got drain(R& rd) {
  Got g;
  pb::FrameChunk c;
  std::vector<uint8_t> cur;
  while (rd->Read(&c)) {
    ++g.chunks;
    if (c.has_header()) g.headers.push_back(c.header());
    EXPECT_EQ(c.offset(), cur.size());
    cur.insert(cur.end(), c.data().begin(), c.data().end());
    if (c.last()) {
      g.frames.push_back(cur);
      cur.clear();
    }
  }
  g.status = rd->Finish();
  return g;
}

Got render(Server& s, const pb::RenderRequest& q, double deadlineS = 60) {
  grpc::ClientContext ctx;
  ctx.set_deadline(deadlineAfter(deadlineS));
  auto rd = s.stub->Render(&ctx, q);
  return drain(rd);
}

Image decode(const std::vector<uint8_t>& b) {
  auto p =
      (std::filesystem::temp_directory_path() / ("hvr-dec-" + std::to_string(::getpid()) + ".exr"))
          .string();
  writeFileAtomic(p, b.data(), b.size());
  Image img = readExr(p);
  std::filesystem::remove(p);
  return img;
}

void expectCode(const grpc::Status& s, grpc::StatusCode code, const std::string& needle) {
  EXPECT_EQ(s.error_code(), code) << s.error_message();
  EXPECT_NE(s.error_message().find(needle), std::string::npos) << s.error_message();
}

}  // namespace

TEST(Service, ListGetAndRenderMatchesInProcess) {
  Server s({});
  grpc::ClientContext c1;
  pb::ListAvatarsResponse list;
  ASSERT_TRUE(s.stub->ListAvatars(&c1, {}, &list).ok());
  ASSERT_EQ(list.avatars_size(), 1);
  EXPECT_EQ(list.avatars(0).name(), "synth");
  EXPECT_EQ(list.avatars(0).vertices(), 18514u);
  EXPECT_GT(list.avatars(0).default_camera().fx(), 0.f);
  grpc::ClientContext c2;
  pb::GetAvatarRequest g;
  g.set_name("nobody");
  pb::AvatarInfo info;
  expectCode(s.stub->GetAvatar(&c2, g, &info), grpc::StatusCode::NOT_FOUND,
             "avatar \"nobody\" not found; served: \"synth\"");
  pb::RenderRequest q = request();
  Got r = render(s, q);
  ASSERT_TRUE(r.status.ok()) << r.status.error_message();
  ASSERT_EQ(r.frames.size(), 1u);
  EXPECT_EQ(r.headers[0].width(), 24u);
  EXPECT_GT(r.headers[0].samples(), 0);
  // The same request in process.
  Avatar av = Avatar::load(fixtureAvatar());
  FrameInput in;
  for (int i = 0; i < 45; ++i) in.pose45[i] = q.frame().pose().hand_pose(i);
  in.root = Vec3f(0.1f, 1.5f, 0.1f);
  in.seed = 3;
  FrameState fs = buildFrame(av, in);
  NeuralRenderParams p;
  autoFrame(fs, 24, 5.f, &p.cam, &p.Th);
  NeuralFrame fr = renderNeural(av, fs, p);
  Image got = decode(r.frames[0]);
  for (auto& ch : fr.image.channels) {
    const Channel* c = got.find(ch.name);
    ASSERT_NE(c, nullptr) << ch.name;
    for (size_t i = 0; i < ch.data.size(); ++i) {
      float want = ch.type == PixelType::Half ? float(Imath::half(ch.data[i])) : ch.data[i];
      ASSERT_EQ(c->data[i], want) << ch.name << " pixel " << i;
    }
  }
  // Twice: the same bytes.
  EXPECT_EQ(render(s, q).frames.at(0), r.frames[0]);
}

// Local renders (hvr render, local batch jobs) run the server's own resolution and stages
// (proto/request.h): the same request gives the same bytes as Render, for an automatic framing, a
// given camera, a left hand and an edit.
TEST(Service, SharedRequestPathGivesRendersBytes) {
  Server s({});
  Avatar av = Avatar::load(fixtureAvatar());
  av.cfg.name = "synth";  // the name it is served by (its file's), which the EXR header records
  FrameCache cache(4);
  std::vector<pb::RenderRequest> qs(4, request(20));
  pb::Camera* c = qs[1].mutable_frame()->mutable_camera();
  c->set_fx(40), c->set_fy(40), c->set_cx(10), c->set_cy(10), c->set_width(20), c->set_height(20);
  for (float v : {0.f, 0.f, 0.5f}) c->add_translation(v);
  for (float v : {0.f, 0.f, 0.f}) qs[1].mutable_frame()->mutable_pose()->add_transl(v);
  qs[2].mutable_frame()->mutable_pose()->set_side("left");
  qs[3].mutable_options()->mutable_edit()->set_light_scale(1.5f);
  qs[3].mutable_options()->mutable_edit()->add_shadow_bones(1);
  for (size_t i = 0; i < qs.size(); ++i) {
    Got r = render(s, qs[i]);
    ASSERT_TRUE(r.status.ok()) << i << ": " << r.status.error_message();
    api::ResolvedFrame rf;
    const grpc::Status st =
        api::resolveFrame(qs[i].frame(), qs[i].options(), "synth", av, {}, "frame", nullptr, &rf);
    ASSERT_TRUE(st.ok()) << st.error_message();
    const NeuralFrame fr = api::renderFrame(av, rf, &cache);
    std::vector<std::string> chans;
    EXPECT_EQ(api::encodeOutput(fr.image, qs[i].options().output(), &chans), r.frames.at(0))
        << "request " << i;
  }
  // Without a server's store an appearance id is refused, naming where appearances live.
  pb::RenderRequest q = request(20);
  q.mutable_options()->set_appearance_id("app-1");
  api::ResolvedFrame rf;
  expectCode(api::resolveFrame(q.frame(), q.options(), "synth", av, {}, "frame", nullptr, &rf),
             grpc::StatusCode::INVALID_ARGUMENT,
             "options.appearance_id \"app-1\": appearances are stored on hvr-server");
}

// ExportMesh: the in-process mesh's bytes, in chunks; a left hand is the mirror image of the right
// hand of the mirrored pose; bad values name the field.
TEST(Service, ExportMeshMatchesInProcess) {
  Server s({});
  // The trained default avatar (the random test avatar's occupancy has no surface to extract).
  const std::string trained =
      std::string(HVR_SOURCE_DIR) + "/assets/avatars/default_right.avatar.safetensors";
  std::filesystem::copy_file(trained, s.dir + "/default_right.avatar.safetensors");
  ASSERT_EQ(s.service->registry().reload(s.dir).loaded.size(),
            1u);  // (the new file; synth is unchanged)
  pb::ExportMeshRequest q;
  q.set_avatar("default_right");
  for (int i = 0; i < 45; ++i) q.mutable_pose()->add_hand_pose(0.05f * float(i % 5));
  for (float v : {0.1f, 1.5f, 0.1f}) q.mutable_pose()->add_global_orient(v);
  q.set_resolution(24);
  q.set_seed(3);
  q.set_chunk_bytes(4096);
  auto exportMesh = [&](const pb::ExportMeshRequest& r, pb::MeshHeader* h) {
    grpc::ClientContext ctx;
    ctx.set_deadline(deadlineAfter(60));
    auto rd = s.stub->ExportMesh(&ctx, r);
    pb::MeshChunk c;
    std::string bytes;
    int chunks = 0;
    while (rd->Read(&c)) {
      if (c.has_header()) *h = c.header();
      EXPECT_EQ(c.offset(), bytes.size());
      bytes += c.data();
      ++chunks;
    }
    const grpc::Status st = rd->Finish();
    EXPECT_TRUE(st.ok()) << st.error_message();
    EXPECT_GT(chunks, 1);
    return bytes;
  };
  pb::MeshHeader h;
  const std::string glb = exportMesh(q, &h);
  EXPECT_EQ(h.encoded_bytes(), glb.size());
  EXPECT_EQ(h.format(), "glb");
  EXPECT_GT(h.vertices(), 100u) << glb.size() << " bytes";
  Avatar av = Avatar::load(trained);
  FrameInput in;
  for (int i = 0; i < 45; ++i) in.pose45[i] = q.pose().hand_pose(i);
  in.root = Vec3f(0.1f, 1.5f, 0.1f);
  in.seed = 3;
  MeshExportOptions opt;
  opt.resolution = 24;
  const FrameState fs = buildFrame(av, in);
  const ExtractedMesh m = avatarMesh(av, fs, opt);  // network-frame metres
  EXPECT_EQ(h.vertices(), uint32_t(m.V.rows()));
  EXPECT_EQ(h.closed(), isClosedManifold(m));
  // transl (0 here) as smplx's: the mesh in the MANO layer's coordinates, its origin moved from the
  // network origin (the posed middle MCP) by -manoOrigin / scale.
  ExtractedMesh placed = m;
  placed.V.rowwise() += HandSide(av, in, Side::Right)
                            .meshTranslation(fs, Vec3f::Zero(), TranslOrigin::Mano)
                            .transpose();
  EXPECT_GT((placed.V - m.V).cwiseAbs().maxCoeff(),
            0.01f);  // (the centre joint is centimetres from MANO's origin)
  EXPECT_EQ(glb, encodeGlb(placed));
  {  // "middle_mcp": the posed middle MCP at transl (0): the network frame as it is
    pb::ExportMeshRequest mid = q;
    mid.mutable_pose()->set_transl_origin("middle_mcp");
    EXPECT_EQ(exportMesh(mid, &h), encodeGlb(m));
  }
  // The left hand of the mirrored pose, as PLY.
  pb::ExportMeshRequest left = q;
  for (int j = 0; j < 15; ++j)
    for (int k : {1, 2})
      left.mutable_pose()->set_hand_pose(3 * j + k, -q.pose().hand_pose(3 * j + k));
  for (int k : {1, 2}) left.mutable_pose()->set_global_orient(k, -q.pose().global_orient(k));
  left.mutable_pose()->set_side("left");
  left.set_format(pb::MESH_FORMAT_PLY);
  ExtractedMesh mirrored = m;
  mirrorMesh(&mirrored);
  FrameInput leftIn = in;  // (its state is the right pose's: mirrorInput(leftIn) == in)
  leftIn.pose45 = mirrorInput(in).pose45;
  leftIn.root = mirrorInput(in).root;
  mirrored.V.rowwise() += HandSide(av, leftIn, Side::Left)
                              .meshTranslation(fs, Vec3f::Zero(), TranslOrigin::Mano)
                              .transpose();
  EXPECT_EQ(exportMesh(left, &h), encodePly(mirrored));
  for (auto [field, set] :
       std::vector<std::pair<std::string, std::function<void(pb::ExportMeshRequest&)>>>{
           {"request.resolution is 4, allowed 8 .. 256",
            [](pb::ExportMeshRequest& r) { r.set_resolution(4); }},
           {"request.level is 1.5", [](pb::ExportMeshRequest& r) { r.set_level(1.5f); }},
           {"request.format is 9",
            [](pb::ExportMeshRequest& r) { r.set_format(pb::MeshFormat(9)); }},
           {"request.pose.hand_pose has 3 values, expected 45", [](pb::ExportMeshRequest& r) {
              r.mutable_pose()->mutable_hand_pose()->Truncate(3);
            }}}) {
    pb::ExportMeshRequest bad = q;
    set(bad);
    grpc::ClientContext ctx;
    auto rd = s.stub->ExportMesh(&ctx, bad);
    pb::MeshChunk c;
    while (rd->Read(&c)) {}
    expectCode(rd->Finish(), grpc::StatusCode::INVALID_ARGUMENT, field);
  }
}

// options.precision reaches the renderer and the EXR header says what ran; f32 fast frames are the
// bytes of the in-process renderer at f32.
TEST(Service, PrecisionOptionSelectsTheGemms) {
  Server s({});
  for (pb::Precision pr : {pb::PRECISION_F32, pb::PRECISION_BF16, pb::PRECISION_AUTO}) {
    auto q = request(24);
    q.mutable_options()->set_sampling(pb::SAMPLING_FAST);
    q.mutable_options()->set_precision(pr);
    Got g = render(s, q);
    ASSERT_TRUE(g.status.ok()) << g.status.error_message();
    ASSERT_EQ(g.frames.size(), 1u);
    const std::string gemm = decode(g.frames[0]).attributes.at("gemm");
    const bool bf = kern::nativeBf16() && pr != pb::PRECISION_F32;
    EXPECT_EQ(gemm.find(" bf16 ") != std::string::npos, bf)
        << gemm << " precision " << int(pr);  // "onednn bf16 <isa>"
  }
}

// "side": "left" on the right avatar: the mirror image of the right hand in the mirrored pose (auto
// framing frames the mirrored hand, so the whole frame flips); an unknown side names the field.
TEST(Service, LeftHandsRenderMirrored) {
  Server s({});
  auto q = request(20);
  Got right = render(s, q);
  ASSERT_TRUE(right.status.ok()) << right.status.error_message();
  auto* pose = q.mutable_frame()->mutable_pose();
  for (int j = 0; j < 15; ++j)
    for (int k : {1, 2}) pose->set_hand_pose(3 * j + k, -pose->hand_pose(3 * j + k));
  for (int k : {1, 2}) pose->set_global_orient(k, -pose->global_orient(k));
  pose->set_side("left");
  Got left = render(s, q);
  ASSERT_TRUE(left.status.ok()) << left.status.error_message();
  const Image r = decode(right.frames.at(0)), l = decode(left.frames.at(0));
  ASSERT_EQ(l.width, 20);
  for (const char* ch : {"R", "A", "Z", "N.X"}) {
    const Channel *cl = l.find(ch), *cr = r.find(ch);
    ASSERT_TRUE(cl && cr) << ch;
    for (int y = 0; y < 20; ++y)
      for (int x = 0; x < 20; ++x) {
        const float want =
                        (std::string(ch) == "N.X" ? -1.f : 1.f) * cr->data[size_t(y * 20 + 19 - x)],
                    got = cl->data[size_t(y * 20 + x)];
        ASSERT_TRUE(got == want || (std::isinf(got) && std::isinf(want)))
            << ch << " " << x << "," << y;
      }
  }
  EXPECT_NE(l.attributes.at("pose").find("\"side\":\"left\""), std::string::npos)
      << l.attributes.at("pose");
  pose->set_side("middle");
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frame.pose.side is \"middle\", expected \"right\" or \"left\"");
}

TEST(Service, InvalidArgumentsNameTheField) {
  server::ServerOptions o;
  o.maxImageSide = 512;
  o.maxFrames = 3;
  Server s(o);
  auto q = request();
  q.mutable_frame()->mutable_pose()->mutable_hand_pose()->RemoveLast();
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frame.pose.hand_pose has 44 values, expected 45");
  q = request();
  q.mutable_frame()->mutable_pose()->set_hand_pose(7, std::nanf(""));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "frame.pose.hand_pose[7]");
  q = request();
  q.mutable_options()->mutable_edit()->set_light_scale(-1);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "options.edit.light_scale is -1, allowed 0 .. 100");
  q = request();
  q.mutable_options()->mutable_edit()->add_shadow_bones(16);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "options.edit.shadow_bones has 16, allowed 0 .. 15");
  q = request();
  q.mutable_options()->mutable_output()->add_layers("sparkles");
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "options.output.layers has \"sparkles\"");
  q = request();
  auto* cam = q.mutable_frame()->mutable_camera();
  cam->set_fx(100);
  cam->set_fy(100);
  cam->set_width(0);
  cam->set_height(10);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frame.camera.width/height are 0x10");
  cam->set_width(4000);
  cam->set_height(4000);
  expectCode(render(s, q).status, grpc::StatusCode::RESOURCE_EXHAUSTED,
             "larger than the server's max image side 512");
  q = request();
  q.mutable_options()->set_precision(pb::Precision(99));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "options.precision is 99");
  q = request();
  q.mutable_options()->set_precision(pb::PRECISION_BF16);  // reference sampling
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "reference sampling always runs f32");
  q = request();
  q.set_avatar("ghost");
  expectCode(render(s, q).status, grpc::StatusCode::NOT_FOUND, "avatar \"ghost\" not found");
  q = request();
  q.mutable_options()->set_appearance_id("app-999");
  expectCode(render(s, q).status, grpc::StatusCode::NOT_FOUND, "appearance \"app-999\" not found");
  pb::RenderSequenceRequest sq;
  sq.set_avatar("synth");
  for (int i = 0; i < 4; ++i) *sq.add_frames() = request().frame();
  grpc::ClientContext ctx;
  auto rd = s.stub->RenderSequence(&ctx, sq);
  expectCode(drain(rd).status, grpc::StatusCode::RESOURCE_EXHAUSTED, "max frames per sequence 3");
}

TEST(Service, AppearancesCreateGetListRenderDelete) {
  Server s({});
  pb::CreateAppearanceRequest cq;
  cq.set_avatar("synth");
  cq.mutable_edit()->set_light_scale(1.5f);
  cq.mutable_edit()->add_shadow_bones(13);
  pb::Appearance a;
  {
    grpc::ClientContext ctx;
    ASSERT_TRUE(s.stub->CreateAppearance(&ctx, cq, &a).ok());
  }
  EXPECT_FALSE(a.id().empty());
  {
    grpc::ClientContext ctx;
    pb::GetAppearanceRequest g;
    g.set_id(a.id());
    pb::Appearance b;
    ASSERT_TRUE(s.stub->GetAppearance(&ctx, g, &b).ok());
    EXPECT_EQ(b.edit().light_scale(), 1.5f);
  }
  {
    grpc::ClientContext ctx;
    pb::ListAppearancesResponse l;
    ASSERT_TRUE(s.stub->ListAppearances(&ctx, {}, &l).ok());
    EXPECT_EQ(l.appearances_size(), 1);
  }
  auto byId = request();
  byId.mutable_options()->set_appearance_id(a.id());
  auto inl = request();
  *inl.mutable_options()->mutable_edit() = cq.edit();
  Got r1 = render(s, byId), r2 = render(s, inl);
  ASSERT_TRUE(r1.status.ok()) << r1.status.error_message();
  {
    // Same pixels (the headers differ: the appearance id is recorded in hvr/edit).
    Image a1 = decode(r1.frames.at(0)), a2 = decode(r2.frames.at(0));
    ASSERT_EQ(a1.channels.size(), a2.channels.size());
    for (auto& c : a1.channels) {
      ASSERT_NE(a2.find(c.name), nullptr) << c.name;
      EXPECT_EQ(c.data, a2.find(c.name)->data)
          << "an appearance id renders like the same inline edit: " << c.name;
    }
    EXPECT_NE(a1.attributes.at("edit").find(a.id()), std::string::npos);
  }
  {
    grpc::ClientContext ctx;
    pb::DeleteAppearanceRequest d;
    d.set_id(a.id());
    pb::DeleteAppearanceResponse dr;
    ASSERT_TRUE(s.stub->DeleteAppearance(&ctx, d, &dr).ok());
  }
  {
    grpc::ClientContext ctx;
    pb::GetAppearanceRequest g;
    g.set_id(a.id());
    pb::Appearance b;
    expectCode(s.stub->GetAppearance(&ctx, g, &b), grpc::StatusCode::NOT_FOUND, "not found");
  }
  cq.mutable_edit()->add_albedo_shift(0.1f);
  grpc::ClientContext ctx;
  expectCode(s.stub->CreateAppearance(&ctx, cq, &a), grpc::StatusCode::INVALID_ARGUMENT,
             "edit.albedo_shift has 1 values, expected 3");
}

TEST(Service, DeadlineCancellationAndAdmission) {
  server::ServerOptions o;
  o.maxConcurrent = 1;
  o.maxQueued = 0;  // no queue: a second render is refused at once
  Server s(o);
  // Deadline: a 96x96 reference frame cannot finish in 150 ms.
  auto big = request(96);
  expectCode(render(s, big, 0.15).status, grpc::StatusCode::DEADLINE_EXCEEDED, "");
  // Admission: while one render runs, a second is refused before any work.
  while (s.service->inFlight() != 0)
    std::this_thread::sleep_for(std::chrono::milliseconds(5));  // the abandoned render stops
  std::thread slow([&] { EXPECT_TRUE(render(s, big).status.ok()); });
  while (s.service->inFlight() == 0) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  const int seen = s.service->inFlight();
  expectCode(render(s, request()).status, grpc::StatusCode::RESOURCE_EXHAUSTED,
             "max queued renders");
  EXPECT_EQ(seen, 1);
  slow.join();
  // Cancellation mid-stream: take the first frame of a sequence, then cancel.
  pb::RenderSequenceRequest sq;
  sq.set_avatar("synth");
  for (int i = 0; i < 6; ++i) *sq.add_frames() = request(48).frame();
  grpc::ClientContext ctx;
  auto rd = s.stub->RenderSequence(&ctx, sq);
  pb::FrameChunk c;
  int frames = 0;
  while (rd->Read(&c))
    if (c.last() && ++frames == 1) ctx.TryCancel();
  EXPECT_EQ(rd->Finish().error_code(), grpc::StatusCode::CANCELLED);
  EXPECT_LT(frames, 6);
}

TEST(Service, SequenceStreamsFramesInOrderWithAttributes) {
  Server s({});
  pb::RenderSequenceRequest sq;
  sq.set_avatar("synth");
  for (int i = 0; i < 3; ++i) {
    *sq.add_frames() = request(16).frame();
    sq.mutable_frames(i)->mutable_pose()->set_hand_pose(0, 0.2f * float(i));
  }
  sq.mutable_options()->mutable_edit()->set_light_scale(1.25f);
  grpc::ClientContext ctx;
  auto rd = s.stub->RenderSequence(&ctx, sq);
  Got g = drain(rd);
  ASSERT_TRUE(g.status.ok()) << g.status.error_message();
  ASSERT_EQ(g.frames.size(), 3u);
  for (uint32_t i = 0; i < 3; ++i) EXPECT_EQ(g.headers[i].index(), i);
  EXPECT_NE(g.frames[0], g.frames[1]);
  Image img = decode(g.frames[2]);
  EXPECT_NE(img.attributes.at("pose").find("hand_pose"), std::string::npos);
  EXPECT_NE(img.attributes.at("edit").find("\"light_scale\":1.25"), std::string::npos)
      << img.attributes.at("edit");
  EXPECT_EQ(img.attributes.at("avatar"), "synth");
}

// A sequence's automatically framed frames share one camera by default (the union of their poses:
// the video does not zoom); FRAMING_FIRST takes the first pose's own, FRAMING_EACH frames each
// anew. The union camera is what core's autoFrameUnion gives for the same poses, left hands
// included.
TEST(Service, SequenceFramingIsSharedByDefault) {
  Server s({});
  pb::RenderSequenceRequest sq;
  sq.set_avatar("synth");
  for (int i = 0; i < 3; ++i) {
    *sq.add_frames() = request(16).frame();
    sq.mutable_frames(i)->mutable_pose()->set_hand_pose(
        2, 0.6f * float(i));  // the hand curls: its bounds change
  }
  sq.mutable_frames(2)->mutable_pose()->set_side("left");
  auto cameras = [&](pb::Framing framing) {
    sq.set_framing(framing);
    grpc::ClientContext ctx;
    auto rd = s.stub->RenderSequence(&ctx, sq);
    Got g = drain(rd);
    EXPECT_TRUE(g.status.ok()) << g.status.error_message();
    std::vector<std::string> cams;
    for (auto& f : g.frames) cams.push_back(decode(f).attributes.at("camera"));
    return cams;
  };
  const auto each = cameras(pb::FRAMING_EACH), uni = cameras(pb::FRAMING_UNION),
             first = cameras(pb::FRAMING_FIRST);
  ASSERT_EQ(each.size(), 3u);
  EXPECT_NE(each[0], each[1]);
  EXPECT_EQ(uni[0], uni[1]);
  EXPECT_EQ(uni[0], uni[2]);
  EXPECT_EQ(first[0], each[0]);
  EXPECT_EQ(first[1], first[0]);
  EXPECT_EQ(first[2], first[0]);
  // The same union in process (frame 2 is the other hand: its state from the mirrored pose).
  Avatar av = Avatar::load(fixtureAvatar());
  std::vector<FrameState> states;
  for (int i = 0; i < 3; ++i) {
    FrameInput in;
    for (int k = 0; k < 45; ++k) in.pose45[k] = sq.frames(i).pose().hand_pose(k);
    in.root = Vec3f(0.1f, 1.5f, 0.1f);
    in.seed = 3;
    states.push_back(buildFrame(av, i == 2 ? mirrorInput(in) : in));
  }
  NeuralCamera cam;
  Vec3f Th;
  autoFrameUnion({&states[0], &states[1], &states[2]}, {false, false, true}, 16,
                 0.5f * av.cfg.scale, &cam, &Th);
  NeuralCamera one;
  Vec3f Th1;
  for (int i = 0; i < 3;
       ++i) {  // it holds every pose: its field of view is at least each pose's own
    autoFrame(states[size_t(i)], 16, 0.5f * av.cfg.scale, &one, &Th1);
    EXPECT_LE(cam.K(0, 0), one.K(0, 0) * (1 + 1e-6f));
  }
  const nlohmann::json j = nlohmann::json::parse(uni[0]);
  EXPECT_NEAR(j.at("fx").get<float>(), cam.K(0, 0), 1e-3f * cam.K(0, 0)) << uni[0];
  EXPECT_NEAR(j.at("cx").get<float>(), cam.K(0, 2), 1e-3f) << uni[0];
  // One framing needs one size.
  sq.mutable_frames(1)->set_size(32);
  sq.set_framing(pb::FRAMING_UNION);
  grpc::ClientContext ctx;
  auto rd = s.stub->RenderSequence(&ctx, sq);
  expectCode(drain(rd).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frames[1] asks for automatic framing at size 32");
}

// GetFraming: the camera and network origin of a sequence's shared framing, for clients that render
// frame by frame (batch jobs): each frame sent with it renders the sequence's bytes; framings of
// two sets merge into the framing of both, bit for bit; bad requests name the field.
TEST(Service, GetFramingGivesTheSequencesFrames) {
  Server s({});
  pb::RenderSequenceRequest sq;
  sq.set_avatar("synth");
  for (int i = 0; i < 3; ++i) {
    *sq.add_frames() = request(16).frame();
    sq.mutable_frames(i)->mutable_pose()->set_hand_pose(2, 0.6f * float(i));
  }
  sq.mutable_frames(2)->mutable_pose()->set_side("left");
  *sq.mutable_options() = request(16).options();
  grpc::ClientContext c0;
  auto rd = s.stub->RenderSequence(&c0, sq);
  Got seq = drain(rd);
  ASSERT_TRUE(seq.status.ok()) << seq.status.error_message();
  auto framing = [&](int from, int to, pb::SharedFraming* out) {
    pb::GetFramingRequest q;
    q.set_avatar("synth");
    for (int i = from; i < to; ++i) *q.add_frames() = sq.frames(i);
    grpc::ClientContext ctx;
    return s.stub->GetFraming(&ctx, q, out);
  };
  pb::SharedFraming all, a, b;
  ASSERT_TRUE(framing(0, 3, &all).ok());
  ASSERT_EQ(all.bounds_size(), 4);
  EXPECT_EQ(all.camera().width(), 16u);
  EXPECT_EQ(all.network_origin(2), 0.5f);
  for (int i = 0; i < 3; ++i) {
    pb::RenderRequest q;
    q.set_avatar("synth");
    *q.mutable_frame() = sq.frames(i);
    api::applyFraming(all, q.mutable_frame());
    *q.mutable_options() = sq.options();
    Got r = render(s, q);
    ASSERT_TRUE(r.status.ok()) << r.status.error_message();
    EXPECT_EQ(r.frames.at(0), seq.frames.at(size_t(i))) << "frame " << i;
  }
  ASSERT_TRUE(framing(0, 2, &a).ok());
  ASSERT_TRUE(framing(2, 3, &b).ok());
  api::mergeFramings(b, &a);
  EXPECT_EQ(a.SerializeAsString(), all.SerializeAsString())
      << a.ShortDebugString() << " vs " << all.ShortDebugString();
  // Errors.
  pb::GetFramingRequest q;
  q.set_avatar("synth");
  *q.add_frames() = sq.frames(0);
  q.set_framing(pb::FRAMING_EACH);
  pb::SharedFraming out;
  grpc::ClientContext c1;
  expectCode(s.stub->GetFraming(&c1, q, &out), grpc::StatusCode::INVALID_ARGUMENT,
             "FRAMING_EACH frames every frame anew");
  q.set_framing(pb::FRAMING_UNION);
  api::applyFraming(all, q.mutable_frames(0));
  grpc::ClientContext c2;
  expectCode(s.stub->GetFraming(&c2, q, &out), grpc::StatusCode::INVALID_ARGUMENT,
             "every frame has a camera");
  pb::RenderRequest bad = request(16);
  for (float v : {0.f, 0.f, 0.5f}) bad.mutable_frame()->add_network_origin(v);
  expectCode(render(s, bad).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frame.network_origin needs a camera");
  bad.mutable_frame()->mutable_network_origin()->RemoveLast();
  *bad.mutable_frame()->mutable_camera() = all.camera();
  expectCode(render(s, bad).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frame.network_origin has 2 values, expected 3 finite");
}

TEST(Service, LargeFrameStreamsInChunks) {
  Server s({});
  auto q = request();
  auto* cam = q.mutable_frame()->mutable_camera();
  cam->set_fx(60);
  cam->set_fy(60);
  cam->set_cx(400);
  cam->set_cy(400);
  cam->set_width(800);
  cam->set_height(800);
  q.mutable_frame()->mutable_pose()->clear_transl();
  for (float v : {0.f, 0.f, 0.5f}) q.mutable_frame()->mutable_pose()->add_transl(v);
  q.mutable_options()->mutable_output()->set_encoding(pb::ENCODING_EXR_NONE);
  q.mutable_options()->mutable_output()->set_chunk_bytes(1 << 20);
  Got r = render(s, q);
  ASSERT_TRUE(r.status.ok()) << r.status.error_message();
  ASSERT_EQ(r.frames.size(), 1u);
  EXPECT_GT(r.frames[0].size(), size_t(4) << 20)
      << "the frame exceeds gRPC's 4 MiB default message size";
  EXPECT_GE(r.chunks, 5);
  Image img = decode(r.frames[0]);
  EXPECT_EQ(img.width, 800);
  double alpha = 0;
  for (float a : img.find("A")->data) alpha += a;
  EXPECT_GT(alpha, 10.0) << "the small hand is in the frame";
}

TEST(Service, ReloadRefusesABrokenFileAndKeepsServing) {
  Server s({});
  const std::string f = s.dir + "/synth.avatar.safetensors";
  {
    // An unchanged file keeps its loaded avatar (a SIGHUP storm costs a stat per file).
    auto before = s.service->registry().get("synth");
    auto rep = s.service->registry().reload(s.dir);
    EXPECT_EQ(rep.unchanged, std::vector<std::string>{"synth"});
    EXPECT_TRUE(rep.loaded.empty());
    EXPECT_EQ(s.service->registry().get("synth"), before);
  }
  { std::ofstream(f, std::ios::trunc) << "not an avatar"; }
  { std::ofstream(s.dir + "/other.avatar.safetensors", std::ios::trunc) << "junk"; }
  auto rep = s.service->registry().reload(s.dir);
  EXPECT_EQ(rep.loaded.size(), 0u);
  EXPECT_EQ(rep.refused.size(), 2u);
  Got r = render(s, request());
  EXPECT_TRUE(r.status.ok()) << "the old avatar keeps serving: " << r.status.error_message();
  std::filesystem::remove(f);
  s.service->registry().reload(s.dir);
  expectCode(render(s, request()).status, grpc::StatusCode::NOT_FOUND,
             "avatar \"synth\" not found; served: none");
}

TEST(Service, LiveNewestPoseWins) {
  Server s({});
  grpc::ClientContext ctx;
  auto rw = s.stub->RenderLive(&ctx);
  const int n = 6;
  for (int i = 0; i < n; ++i) {
    pb::LiveRequest q;
    q.set_pose_id(uint64_t(100 + i));
    *q.mutable_render() = request(32);
    q.mutable_render()->mutable_frame()->mutable_pose()->set_hand_pose(0, 0.1f * float(i));
    ASSERT_TRUE(rw->Write(q));
  }
  rw->WritesDone();
  Got g = drain(rw);
  ASSERT_TRUE(g.status.ok()) << g.status.error_message();
  ASSERT_GE(g.headers.size(), 1u);
  size_t skipped = 0;
  for (auto& h : g.headers) skipped += size_t(h.skipped_pose_ids_size());
  EXPECT_EQ(g.headers.size() + skipped, size_t(n))
      << "every pose is either rendered or reported skipped";
  EXPECT_EQ(g.headers.back().pose_id(), uint64_t(100 + n - 1))
      << "the newest pose is always rendered";
  EXPECT_LT(g.headers.size(), size_t(n))
      << "the client outran the server, so some poses were skipped";
}

// Progressive live frames: a pose's preview comes first, at 1/preview_scale of the size with the
// camera scaled to it (explicit cameras keep their pixel centres), then its full frame once no
// newer pose is waiting; the full frame is the bytes of a plain Render. preview_scale above 8 is
// refused.
TEST(Service, LivePreviewThenFullFrame) {
  Server s({});
  auto q0 = request(32);
  auto* cam = q0.mutable_frame()->mutable_camera();
  cam->set_fx(60);
  cam->set_fy(60);
  cam->set_cx(15.5f);
  cam->set_cy(15.5f);
  cam->set_width(32);
  cam->set_height(32);
  for (float v : {0.f, 0.f, 0.5f}) cam->add_translation(v);
  grpc::ClientContext ctx;
  auto rw = s.stub->RenderLive(&ctx);
  pb::LiveRequest q;
  q.set_pose_id(7);
  q.set_preview_scale(4);
  *q.mutable_render() = q0;
  ASSERT_TRUE(rw->Write(q));
  rw->WritesDone();
  Got g = drain(rw);
  ASSERT_TRUE(g.status.ok()) << g.status.error_message();
  ASSERT_EQ(g.headers.size(), 2u);
  EXPECT_TRUE(g.headers[0].preview());
  EXPECT_EQ(g.headers[0].width(), 8u);
  EXPECT_EQ(g.headers[0].height(), 8u);
  EXPECT_FALSE(g.headers[1].preview());
  EXPECT_EQ(g.headers[1].width(), 32u);
  EXPECT_EQ(g.headers[1].pose_id(), 7u);
  Got plain = render(s, q0);
  ASSERT_TRUE(plain.status.ok());
  EXPECT_EQ(decode(g.frames[1]).channels.size(), decode(plain.frames[0]).channels.size());
  const Image a = decode(g.frames[1]), b = decode(plain.frames[0]);
  for (size_t c = 0; c < a.channels.size(); ++c)
    EXPECT_EQ(a.channels[c].data, b.channels[c].data) << a.channels[c].name;
  grpc::ClientContext ctx2;
  auto rw2 = s.stub->RenderLive(&ctx2);
  q.set_preview_scale(9);
  ASSERT_TRUE(rw2->Write(q));
  rw2->WritesDone();
  expectCode(drain(rw2).status, grpc::StatusCode::INVALID_ARGUMENT, "preview_scale is 9");
}

// ---------------------------------------------------------------------------------------------
// Reliability regressions (issue 12): each failed on the code before it.

namespace {
pb::LiveRequest livePose(uint64_t id, int size = 16) {
  pb::LiveRequest q;
  q.set_pose_id(id);
  *q.mutable_render() = request(size);
  return q;
}
}  // namespace

// Idle RenderLive streams (one that never sent a pose, one that sent one and went quiet) hold no
// render slot: with one slot, renders still succeed at once. The idle timeout closes both streams;
// the one that had sent a pose is told why in a frame before the call ends.
TEST(Service, IdleLiveStreamsHoldNoSlotAndTimeOut) {
  server::ServerOptions o;
  o.maxConcurrent = 1;
  o.maxQueued = 0;                  // a held slot would show as RESOURCE_EXHAUSTED at once
  o.streamIdleS = 6 * timeScale();  // long enough for the renders below even under ASan
  Server s(o);
  grpc::ClientContext silentCtx, quietCtx;
  auto silent = s.stub->RenderLive(&silentCtx);
  auto quiet = s.stub->RenderLive(&quietCtx);
  ASSERT_TRUE(quiet->Write(livePose(1)));
  pb::FrameChunk c;
  ASSERT_TRUE(quiet->Read(&c));  // its frame came: the stream is now idle
  ASSERT_TRUE(c.has_header());
  EXPECT_EQ(c.header().error_code(), 0);
  for (int i = 0; i < 200 && s.service->openStreams() < 2; ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  ASSERT_EQ(s.service->openStreams(), 2);
  for (int i = 0; i < 2; ++i) {
    Got r = render(s, request(16));
    EXPECT_TRUE(r.status.ok()) << "render " << i
                               << " beside two idle streams: " << r.status.error_message();
  }
  EXPECT_EQ(s.service->openStreams(), 2) << "the renders ran while both streams were open";
  // Idle timeout: the quiet stream gets a frame saying why, then the call ends; the silent one just
  // ends.
  Got q = drain(quiet);
  ASSERT_GE(q.headers.size(), 1u);
  EXPECT_EQ(q.headers.back().error_code(), int(grpc::StatusCode::DEADLINE_EXCEEDED));
  EXPECT_NE(q.headers.back().error_message().find("idle timeout"), std::string::npos)
      << q.headers.back().error_message();
  EXPECT_FALSE(q.status.ok());
  EXPECT_FALSE(drain(silent).status.ok());
  for (int i = 0; i < 200 && s.service->openStreams() != 0; ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  EXPECT_EQ(s.service->openStreams(), 0);
}

// More streaming calls than --max-streams: RESOURCE_EXHAUSTED at once, naming the limit.
TEST(Service, StreamCapRefusesExtraStreams) {
  server::ServerOptions o;
  o.maxStreams = 2;
  o.streamIdleS = 20;
  Server s(o);
  grpc::ClientContext c1, c2, c3;
  auto a = s.stub->RenderLive(&c1);
  auto b = s.stub->RenderLive(&c2);
  for (int i = 0; i < 400 && s.service->openStreams() < 2; ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  ASSERT_EQ(s.service->openStreams(), 2);
  auto extra = s.stub->RenderLive(&c3);
  expectCode(drain(extra).status, grpc::StatusCode::RESOURCE_EXHAUSTED, "max streams");
  c1.TryCancel();
  c2.TryCancel();
  drain(a);
  drain(b);
}

// A sequence takes a slot per frame: with one slot, a Render sent while a 5-frame sequence runs
// waits for one frame (queued), not for the whole sequence, and reports its queue time.
TEST(Service, SequenceTakesASlotPerFrame) {
  server::ServerOptions o;
  o.maxConcurrent = 1;
  Server s(o);
  pb::RenderSequenceRequest sq;
  sq.set_avatar("synth");
  for (int i = 0; i < 5; ++i) *sq.add_frames() = request(40).frame();
  grpc::ClientContext ctx;
  auto rd = s.stub->RenderSequence(&ctx, sq);
  pb::FrameChunk c;
  ASSERT_TRUE(rd->Read(&c));  // frame 0 arrived: the sequence is running
  Got r = render(s, request(16));
  ASSERT_TRUE(r.status.ok()) << r.status.error_message();
  int frames = 0;
  while (rd->Read(&c))
    if (c.last()) ++frames;
  ASSERT_TRUE(rd->Finish().ok());
  EXPECT_GE(frames, 3) << "the render finished while the sequence still had frames to go";
}

// A bad first pose ends RenderLive with its real status (it was CANCELLED); a bad later pose is
// reported in its own frame and the stream goes on.
TEST(Service, LiveReportsBadPosesWithTheirStatus) {
  Server s({});
  {
    grpc::ClientContext ctx;
    auto rw = s.stub->RenderLive(&ctx);
    auto q = livePose(1);
    q.mutable_render()->mutable_frame()->mutable_pose()->mutable_hand_pose()->RemoveLast();
    ASSERT_TRUE(rw->Write(q));
    expectCode(drain(rw).status, grpc::StatusCode::INVALID_ARGUMENT,
               "render.frame.pose.hand_pose has 44 values, expected 45");
  }
  grpc::ClientContext ctx;
  auto rw = s.stub->RenderLive(&ctx);
  ASSERT_TRUE(rw->Write(livePose(1)));
  pb::FrameChunk c;
  ASSERT_TRUE(rw->Read(&c));
  auto bad = livePose(2);
  bad.mutable_render()->mutable_frame()->mutable_pose()->set_hand_pose(3, std::nanf(""));
  ASSERT_TRUE(rw->Write(bad));
  while (!c.has_header() || c.header().pose_id() != 2) ASSERT_TRUE(rw->Read(&c));
  EXPECT_EQ(c.header().error_code(), int(grpc::StatusCode::INVALID_ARGUMENT));
  EXPECT_NE(c.header().error_message().find("render.frame.pose.hand_pose[3]"), std::string::npos)
      << c.header().error_message();
  EXPECT_TRUE(c.last());
  ASSERT_TRUE(rw->Write(livePose(3)));
  rw->WritesDone();
  Got g = drain(rw);
  ASSERT_TRUE(g.status.ok()) << g.status.error_message();
  ASSERT_FALSE(g.headers.empty());
  EXPECT_EQ(g.headers.back().pose_id(), 3u);
  EXPECT_EQ(g.headers.back().error_code(), 0);
}

// Unknown enum values, translations beyond the limit (finite, but unusable: a camera 2e18 m away
// made Embree abort) and over-long edits are INVALID_ARGUMENT naming the field.
TEST(Service, RefusesUnknownEnumsAndOutOfRangeValues) {
  Server s({});
  auto q = request();
  q.mutable_options()->set_sampling(pb::Sampling(99));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "options.sampling is 99");
  q = request();
  q.mutable_options()->mutable_output()->set_encoding(pb::Encoding(99));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "options.output.encoding is 99");
  q = request();
  auto* cam = q.mutable_frame()->mutable_camera();
  cam->set_fx(480);
  cam->set_fy(480);
  cam->set_cx(8);
  cam->set_cy(8);
  cam->set_width(16);
  cam->set_height(16);
  for (float v : {2e18f, 0.f, 0.f}) cam->add_translation(v);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "frame.camera.translation[0] is 2e+18, allowed -1000 .. 1000");
  q = request();
  for (float v : {0.f, 3e37f, 0.f}) q.mutable_frame()->mutable_pose()->add_transl(v);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "frame.pose.transl[1]");
  q = request();
  for (int i = 0; i < 17; ++i)
    q.mutable_options()->mutable_edit()->add_shadow_bones(uint32_t(i % 16));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "options.edit.shadow_bones has 17 entries, allowed at most 16");
  q = request();
  for (uint32_t b : {5u, 11u, 5u}) q.mutable_options()->mutable_edit()->add_shadow_bones(b);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT,
             "options.edit.shadow_bones has bone 5 twice");
}

// The appearance store is bounded and its ids are unguessable (128 random bits, not a counter).
TEST(Service, AppearanceStoreIsBoundedWithRandomIds) {
  server::ServerOptions o;
  o.maxAppearances = 3;
  Server s(o);
  pb::CreateAppearanceRequest cq;
  cq.set_avatar("synth");
  cq.mutable_edit()->set_light_scale(1.2f);
  std::set<std::string> ids;
  for (int i = 0; i < 3; ++i) {
    grpc::ClientContext ctx;
    pb::Appearance a;
    ASSERT_TRUE(s.stub->CreateAppearance(&ctx, cq, &a).ok());
    EXPECT_EQ(a.id().size(), 4u + 32u) << a.id();
    EXPECT_EQ(a.id().find_first_not_of("0123456789abcdef", 4), std::string::npos) << a.id();
    ids.insert(a.id());
  }
  EXPECT_EQ(ids.size(), 3u);
  grpc::ClientContext ctx;
  pb::Appearance a;
  expectCode(s.stub->CreateAppearance(&ctx, cq, &a), grpc::StatusCode::RESOURCE_EXHAUSTED,
             "max appearances");
}

// Client strings reach the log escaped and cut: a name with a newline cannot forge a log line, and
// a 10 MB name gives a short error (it overflowed gRPC's metadata limit before).
TEST(Service, LogAndErrorsEscapeClientStrings) {
  Server s({});  // for its avatar folder; the service below logs
  {
    server::ServerOptions o;
    o.avatarsDir = s.dir;
    auto reg = std::make_shared<server::AvatarRegistry>();
    reg->reload(s.dir);
    auto svc = std::make_unique<server::HandRendererService>(o, reg);
    grpc::ServerBuilder b;
    int port = 0;
    b.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    b.RegisterService(svc.get());
    b.SetMaxReceiveMessageSize(16 << 20);  // as hvr-server
    auto srv = b.BuildAndStart();
    auto stub = pb::HandRenderer::NewStub(grpc::CreateChannel("127.0.0.1:" + std::to_string(port),
                                                              grpc::InsecureChannelCredentials()));
    testing::internal::CaptureStderr();
    auto q = request();
    q.set_avatar("evil\nhvr-server: id=999 rpc=Render forged=1");
    {
      grpc::ClientContext ctx;
      auto rd = stub->Render(&ctx, q);
      expectCode(drain(rd).status, grpc::StatusCode::NOT_FOUND, "avatar \"evil\\x0ahvr-server");
    }
    q.set_avatar(std::string(10 << 20, 'n'));
    grpc::ClientContext ctx;
    ctx.set_deadline(deadlineAfter(30));
    auto rd = stub->Render(&ctx, q);
    Got g = drain(rd);
    const std::string err = testing::internal::GetCapturedStderr();
    EXPECT_EQ(g.status.error_code(), grpc::StatusCode::NOT_FOUND)
        << g.status.error_message().substr(0, 200);
    EXPECT_LT(g.status.error_message().size(), 400u);
    int lines = 0;
    std::istringstream in(err);
    for (std::string l; std::getline(in, l);) {
      ++lines;
      EXPECT_EQ(l.rfind("hvr-server: id=", 0), 0u) << l.substr(0, 200);
      EXPECT_LT(l.size(), 1000u);
    }
    EXPECT_EQ(lines, 2) << "one line per request";
    srv->Shutdown();
  }
}

// PNG frames are encoded in memory: an unwritable TMPDIR does not matter.
TEST(Service, PngEncodingNeedsNoTemporaryFile) {
  Server s({});
  const char* old = std::getenv("TMPDIR");
  const std::string keep = old ? old : "";
  setenv("TMPDIR", "/proc/hvr-no-such-dir", 1);
  auto q = request(16);
  q.mutable_options()->mutable_output()->set_encoding(pb::ENCODING_PNG);
  Got g = render(s, q);
  if (old)
    setenv("TMPDIR", keep.c_str(), 1);
  else
    unsetenv("TMPDIR");
  ASSERT_TRUE(g.status.ok()) << g.status.error_message();
  ASSERT_EQ(g.frames.size(), 1u);
  ASSERT_GT(g.frames[0].size(), 8u);
  EXPECT_EQ(std::string(g.frames[0].begin() + 1, g.frames[0].begin() + 4), "PNG");
}

// TLS and mTLS with certificates made at test time (openssl): a TLS client renders; a plaintext
// client and, under mTLS, a client without a certificate are refused.
namespace {
std::string slurp(const std::string& p) {
  const auto b = readFileBytes(p);
  return std::string(b.begin(), b.end());
}
struct Pki {
  std::string dir, ca, serverCert, serverKey, clientCert, clientKey;
  explicit Pki(const std::string& tag = "") {
    dir = (std::filesystem::temp_directory_path() / ("hvr-pki-" + std::to_string(::getpid()) + tag))
              .string();
    std::filesystem::create_directories(dir);
    const std::string d = dir;
    const std::string cmd = "cd " + d +
                            " && openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out "
                            "ca.pem -days 2 -subj /CN=hvr-test-ca 2>/dev/null"
                            " && openssl req -newkey rsa:2048 -nodes -keyout server.key -out "
                            "server.csr -subj /CN=localhost 2>/dev/null"
                            " && printf 'subjectAltName=DNS:localhost,IP:127.0.0.1\\n' > san.ext"
                            " && openssl x509 -req -in server.csr -CA ca.pem -CAkey ca.key "
                            "-CAcreateserial -out server.pem -days 2 -extfile san.ext 2>/dev/null"
                            " && openssl req -newkey rsa:2048 -nodes -keyout client.key -out "
                            "client.csr -subj /CN=hvr-test-client 2>/dev/null"
                            " && openssl x509 -req -in client.csr -CA ca.pem -CAkey ca.key "
                            "-CAcreateserial -out client.pem -days 2 2>/dev/null";
    EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
    ca = slurp(d + "/ca.pem");
    serverCert = slurp(d + "/server.pem");
    serverKey = slurp(d + "/server.key");
    clientCert = slurp(d + "/client.pem");
    clientKey = slurp(d + "/client.key");
  }
  ~Pki() { std::filesystem::remove_all(dir); }
};
}  // namespace

TEST(Service, TlsAndMutualTls) {
  Pki pki;
  ASSERT_FALSE(pki.serverCert.empty());
  grpc::SslCredentialsOptions clientTls;
  clientTls.pem_root_certs = pki.ca;
  for (bool mutual : {false, true}) {
    grpc::SslServerCredentialsOptions so(
        mutual ? GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY
               : GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
    so.pem_key_cert_pairs.push_back({pki.serverKey, pki.serverCert});
    if (mutual) so.pem_root_certs = pki.ca;
    grpc::SslCredentialsOptions withCert = clientTls;
    withCert.pem_cert_chain = pki.clientCert;
    withCert.pem_private_key = pki.clientKey;
    Server s({}, grpc::SslServerCredentials(so),
             grpc::SslCredentials(mutual ? withCert : clientTls));
    Got ok = render(s, request(16), 20);
    EXPECT_TRUE(ok.status.ok()) << (mutual ? "mTLS: " : "TLS: ") << ok.status.error_message();
    {
      auto plain = s.connect(grpc::InsecureChannelCredentials());
      grpc::ClientContext ctx;
      ctx.set_deadline(deadlineAfter(5));
      pb::ListAvatarsResponse r;
      EXPECT_EQ(plain->ListAvatars(&ctx, {}, &r).error_code(), grpc::StatusCode::UNAVAILABLE)
          << "plaintext to a TLS server";
    }
    if (mutual) {
      auto noCert = s.connect(grpc::SslCredentials(clientTls));
      grpc::ClientContext ctx;
      ctx.set_deadline(deadlineAfter(5));
      pb::ListAvatarsResponse r;
      EXPECT_EQ(noCert->ListAvatars(&ctx, {}, &r).error_code(), grpc::StatusCode::UNAVAILABLE)
          << "mTLS without a client certificate";
    }
  }
}

// TLS from files that rotate: hvr-server's credentials (tlsServerCredentials, as
// --tls-cert/--tls-key) serve a new certificate after the files change, without a restart; clients
// trusting only the old CA are then refused.
TEST(Service, TlsCertificatesRotateWithoutRestart) {
  Pki a("-a"), b("-b");
  const std::string dir = a.dir + "-live";
  std::filesystem::create_directories(dir);
  auto put =
      [&](const Pki& p) {  // the key and the chain, each replaced atomically (as cert-manager does)
        for (auto [name, text] : {std::pair{"tls.key", &p.serverKey}, {"tls.crt", &p.serverCert}}) {
          std::ofstream(dir + "/" + name + ".tmp") << *text;
          std::filesystem::rename(dir + "/" + name + ".tmp", dir + "/" + name);
        }
      };
  put(a);
  auto trusting = [](const Pki& p) {
    grpc::SslCredentialsOptions o;
    o.pem_root_certs = p.ca;
    return grpc::SslCredentials(o);
  };
  auto listWith = [](Server& s, std::shared_ptr<grpc::ChannelCredentials> c) {
    auto stub = s.connect(c, "localhost");
    grpc::ClientContext ctx;
    ctx.set_deadline(deadlineAfter(5));
    pb::ListAvatarsResponse r;
    return stub->ListAvatars(&ctx, {}, &r).error_code();
  };
  Server s({}, server::tlsServerCredentials(dir + "/tls.crt", dir + "/tls.key", "", 1),
           trusting(a));
  EXPECT_EQ(listWith(s, trusting(a)), grpc::StatusCode::OK) << "the first certificate";
  put(b);
  grpc::StatusCode withB = grpc::StatusCode::UNAVAILABLE;
  for (int i = 0; i < 40 && withB != grpc::StatusCode::OK;
       ++i) {  // the watcher checks every second
    std::this_thread::sleep_for(std::chrono::milliseconds(250));
    withB = listWith(s, trusting(b));
  }
  EXPECT_EQ(withB, grpc::StatusCode::OK) << "the rotated certificate is served";
  EXPECT_EQ(listWith(s, trusting(a)), grpc::StatusCode::UNAVAILABLE)
      << "the old CA no longer verifies the server";
  EXPECT_THROW(server::tlsServerCredentials(dir + "/missing.crt", dir + "/tls.key", "", 1),
               std::exception);
  std::filesystem::remove_all(dir);
}

// Bearer tokens: no or a wrong token is UNAUTHENTICATED; appearances are the creating tenant's own
// (another tenant gets PERMISSION_DENIED and does not see them listed); per-tenant quotas hold.
TEST(Service, TokensAuthenticateAndScopeAppearances) {
  const std::string tf =
      (std::filesystem::temp_directory_path() / ("hvr-tokens-" + std::to_string(::getpid())))
          .string();
  {
    std::ofstream(tf) << "# test tokens\n"
                         "alice aaaaaaaaaaaaaaaaaaaaaaaa max_appearances=1\n"
                         "bob   bbbbbbbbbbbbbbbbbbbbbbbb max_concurrent=1\n";
  }
  auto tokens = std::make_shared<server::TokenStore>();
  tokens->load(tf);
  EXPECT_EQ(tokens->size(), 2u);
  Server s({}, grpc::InsecureServerCredentials(), grpc::InsecureChannelCredentials(), tokens);
  auto as = [](grpc::ClientContext* c, const std::string& tok) {
    c->AddMetadata("authorization", "Bearer " + tok);
    c->set_deadline(deadlineAfter(60));
  };
  {
    expectCode(render(s, request(16)).status, grpc::StatusCode::UNAUTHENTICATED, "needs a token");
    grpc::ClientContext c;
    as(&c, "wrongwrongwrongwrongwrong");
    pb::ListAvatarsResponse r;
    expectCode(s.stub->ListAvatars(&c, {}, &r), grpc::StatusCode::UNAUTHENTICATED, "unknown token");
  }
  {
    grpc::ClientContext c;
    as(&c, "bbbbbbbbbbbbbbbbbbbbbbbb");
    auto rd = s.stub->Render(&c, request(16));
    EXPECT_TRUE(drain(rd).status.ok());
  }
  pb::CreateAppearanceRequest cq;
  cq.set_avatar("synth");
  cq.mutable_edit()->set_light_scale(1.3f);
  pb::Appearance mine;
  {
    grpc::ClientContext c;
    as(&c, "aaaaaaaaaaaaaaaaaaaaaaaa");
    ASSERT_TRUE(s.stub->CreateAppearance(&c, cq, &mine).ok());
  }
  {
    grpc::ClientContext c;
    as(&c, "aaaaaaaaaaaaaaaaaaaaaaaa");
    pb::Appearance a2;
    expectCode(s.stub->CreateAppearance(&c, cq, &a2), grpc::StatusCode::RESOURCE_EXHAUSTED,
               "max_appearances");
  }
  {
    grpc::ClientContext c;
    as(&c, "bbbbbbbbbbbbbbbbbbbbbbbb");
    pb::GetAppearanceRequest g;
    g.set_id(mine.id());
    pb::Appearance a;
    expectCode(s.stub->GetAppearance(&c, g, &a), grpc::StatusCode::PERMISSION_DENIED,
               "belongs to another tenant");
  }
  {
    grpc::ClientContext c;
    as(&c, "bbbbbbbbbbbbbbbbbbbbbbbb");
    pb::ListAppearancesResponse l;
    ASSERT_TRUE(s.stub->ListAppearances(&c, {}, &l).ok());
    EXPECT_EQ(l.appearances_size(), 0) << "bob does not see alice's appearance";
    auto q = request(16);
    q.mutable_options()->set_appearance_id(mine.id());
    grpc::ClientContext c2;
    as(&c2, "bbbbbbbbbbbbbbbbbbbbbbbb");
    auto rd = s.stub->Render(&c2, q);
    expectCode(drain(rd).status, grpc::StatusCode::PERMISSION_DENIED, "belongs to another tenant");
  }
  {
    grpc::ClientContext c;
    as(&c, "aaaaaaaaaaaaaaaaaaaaaaaa");
    auto q = request(16);
    q.mutable_options()->set_appearance_id(mine.id());
    auto rd = s.stub->Render(&c, q);
    EXPECT_TRUE(drain(rd).status.ok());
  }
  // bob: max_concurrent=1 -> while a big render of his runs, his second is refused; alice is not
  // affected.
  std::thread slow([&] {
    grpc::ClientContext c;
    as(&c, "bbbbbbbbbbbbbbbbbbbbbbbb");
    auto rd = s.stub->Render(&c, request(96));
    EXPECT_TRUE(drain(rd).status.ok());
  });
  while (s.service->inFlight() == 0) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  {
    grpc::ClientContext c;
    as(&c, "bbbbbbbbbbbbbbbbbbbbbbbb");
    auto rd = s.stub->Render(&c, request(16));
    expectCode(drain(rd).status, grpc::StatusCode::RESOURCE_EXHAUSTED, "its max_concurrent");
  }
  {
    grpc::ClientContext c;
    as(&c, "aaaaaaaaaaaaaaaaaaaaaaaa");
    auto rd = s.stub->Render(&c, request(16));
    EXPECT_TRUE(drain(rd).status.ok()) << "another tenant queues and renders";
  }
  slow.join();
  // A broken token file is refused naming the line; the old tokens stay in force.
  { std::ofstream(tf) << "carol short\n"; }
  try {
    tokens->load(tf);
    ADD_FAILURE() << "a short token was accepted";
  } catch (const hvr::Error& e) {
    EXPECT_NE(std::string(e.what()).find("line 1"), std::string::npos) << e.what();
  }
  EXPECT_EQ(tokens->size(), 2u);
  std::filesystem::remove(tf);
}
