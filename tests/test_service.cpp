// In-process tests of hvr-server's service: every RPC and error code, deadline, cancellation,
// admission, a > 4 MiB frame in chunks, reload of a broken avatar file.
#include <gtest/gtest.h>

#include "kernels/gemm.h"
#include <grpcpp/grpcpp.h>

#include <filesystem>
#include <fstream>
#include <thread>

#include "core/error.h"
#include "core/image_io.h"
#include <Imath/half.h>
#include "server/service.h"

using namespace hvr;
namespace pb = hvr::v1;

namespace {

std::string fixtureAvatar() { return std::string(HVR_BINARY_DIR) + "/fixtures/avatar/avatar.safetensors"; }

struct Server {
  std::string dir;
  std::unique_ptr<server::HandRendererService> service;
  std::unique_ptr<grpc::Server> grpc;
  std::unique_ptr<pb::HandRenderer::Stub> stub;
  explicit Server(server::ServerOptions opt) {
    dir = (std::filesystem::temp_directory_path() / ("hvr-svc-" + std::to_string(::getpid()) + "-" + std::to_string(counter()++))).string();
    std::filesystem::create_directories(dir);
    std::filesystem::copy_file(fixtureAvatar(), dir + "/synth.avatar.safetensors", std::filesystem::copy_options::overwrite_existing);
    opt.avatarsDir = dir;
    opt.quiet = true;
    auto reg = std::make_shared<server::AvatarRegistry>();
    auto rep = reg->reload(dir);
    EXPECT_EQ(rep.loaded.size(), 1u);
    service = std::make_unique<server::HandRendererService>(opt, reg);
    grpc::ServerBuilder b;
    int port = 0;
    b.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    b.RegisterService(service.get());
    grpc = b.BuildAndStart();
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(8 << 20);
    stub = pb::HandRenderer::NewStub(grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials(), args));
  }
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
  for (int i = 0; i < 45; ++i) q.mutable_frame()->mutable_pose()->add_hand_pose(0.05f * float(i % 5));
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
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(int64_t(deadlineS * 1000)));
  auto rd = s.stub->Render(&ctx, q);
  return drain(rd);
}

Image decode(const std::vector<uint8_t>& b) {
  auto p = (std::filesystem::temp_directory_path() / ("hvr-dec-" + std::to_string(::getpid()) + ".exr")).string();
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
  expectCode(s.stub->GetAvatar(&c2, g, &info), grpc::StatusCode::NOT_FOUND, "avatar 'nobody' not found");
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

// options.precision reaches the renderer and the EXR header says what ran; f32 fast frames are the bytes
// of the in-process renderer at f32.
TEST(Service, PrecisionOptionSelectsTheGemms) {
  Server s({});
  for (pb::Precision pr : {pb::PRECISION_F32, pb::PRECISION_BF16, pb::PRECISION_AUTO}) {
    auto q = request(24);
    q.mutable_options()->set_sampling(pb::SAMPLING_FAST);
    q.mutable_options()->set_precision(pr);
    Got g = render(s, q);
    ASSERT_TRUE(g.status.ok()) << g.status.error_message();
    ASSERT_EQ(g.frames.size(), 1u);
    const std::string gemm = decode(g.frames[0]).attributes.at("hvr/gemm");
    const bool bf = kern::nativeBf16() && pr != pb::PRECISION_F32;
    EXPECT_EQ(gemm.find(" bf16 ") != std::string::npos, bf) << gemm << " precision " << int(pr);  // "onednn bf16 <isa>"
  }
}

TEST(Service, InvalidArgumentsNameTheField) {
  server::ServerOptions o;
  o.maxImageSide = 512;
  o.maxFrames = 3;
  Server s(o);
  auto q = request();
  q.mutable_frame()->mutable_pose()->mutable_hand_pose()->RemoveLast();
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "frame.pose.hand_pose has 44 values, expected 45");
  q = request();
  q.mutable_frame()->mutable_pose()->set_hand_pose(7, std::nanf(""));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "frame.pose.hand_pose[7]");
  q = request();
  q.mutable_options()->mutable_edit()->set_light_scale(-1);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "options.edit.light_scale is -1, allowed 0 .. 100");
  q = request();
  q.mutable_options()->mutable_edit()->add_shadow_bones(16);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "options.edit.shadow_bones has 16, allowed 0 .. 15");
  q = request();
  q.mutable_options()->mutable_output()->add_layers("sparkles");
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "options.output.layers has 'sparkles'");
  q = request();
  auto* cam = q.mutable_frame()->mutable_camera();
  cam->set_fx(100); cam->set_fy(100); cam->set_width(0); cam->set_height(10);
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "frame.camera.width/height are 0x10");
  cam->set_width(4000); cam->set_height(4000);
  expectCode(render(s, q).status, grpc::StatusCode::RESOURCE_EXHAUSTED, "larger than the server's max image side 512");
  q = request();
  q.mutable_options()->set_precision(pb::Precision(99));
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "options.precision is 99");
  q = request();
  q.mutable_options()->set_precision(pb::PRECISION_BF16);  // reference sampling
  expectCode(render(s, q).status, grpc::StatusCode::INVALID_ARGUMENT, "reference sampling always runs f32");
  q = request();
  q.set_avatar("ghost");
  expectCode(render(s, q).status, grpc::StatusCode::NOT_FOUND, "avatar 'ghost' not found");
  q = request();
  q.mutable_options()->set_appearance_id("app-999");
  expectCode(render(s, q).status, grpc::StatusCode::NOT_FOUND, "appearance 'app-999' not found");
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
      EXPECT_EQ(c.data, a2.find(c.name)->data) << "an appearance id renders like the same inline edit: " << c.name;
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
  expectCode(s.stub->CreateAppearance(&ctx, cq, &a), grpc::StatusCode::INVALID_ARGUMENT, "edit.albedo_shift has 1 values, expected 3");
}

TEST(Service, DeadlineCancellationAndAdmission) {
  server::ServerOptions o;
  o.maxConcurrent = 1;
  Server s(o);
  // Deadline: a 96x96 reference frame cannot finish in 150 ms.
  auto big = request(96);
  expectCode(render(s, big, 0.15).status, grpc::StatusCode::DEADLINE_EXCEEDED, "");
  // Admission: while one render runs, a second is refused before any work.
  while (s.service->inFlight() != 0) std::this_thread::sleep_for(std::chrono::milliseconds(5));  // the abandoned render stops
  std::thread slow([&] { EXPECT_TRUE(render(s, big).status.ok()); });
  while (s.service->inFlight() == 0) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  const int seen = s.service->inFlight();
  expectCode(render(s, request()).status, grpc::StatusCode::RESOURCE_EXHAUSTED, "max concurrent renders");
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
  EXPECT_NE(img.attributes.at("edit").find("\"light_scale\":1.25"), std::string::npos) << img.attributes.at("edit");
  EXPECT_EQ(img.attributes.at("avatar"), "synth");
}

TEST(Service, LargeFrameStreamsInChunks) {
  Server s({});
  auto q = request();
  auto* cam = q.mutable_frame()->mutable_camera();
  cam->set_fx(60); cam->set_fy(60); cam->set_cx(400); cam->set_cy(400); cam->set_width(800); cam->set_height(800);
  q.mutable_frame()->mutable_pose()->clear_transl();
  for (float v : {0.f, 0.f, 0.5f}) q.mutable_frame()->mutable_pose()->add_transl(v);
  q.mutable_options()->mutable_output()->set_encoding(pb::ENCODING_EXR_NONE);
  q.mutable_options()->mutable_output()->set_chunk_bytes(1 << 20);
  Got r = render(s, q);
  ASSERT_TRUE(r.status.ok()) << r.status.error_message();
  ASSERT_EQ(r.frames.size(), 1u);
  EXPECT_GT(r.frames[0].size(), size_t(4) << 20) << "the frame exceeds gRPC's 4 MiB default message size";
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
  { std::ofstream(f, std::ios::trunc) << "not an avatar"; }
  { std::ofstream(s.dir + "/other.avatar.safetensors", std::ios::trunc) << "junk"; }
  auto rep = s.service->registry().reload(s.dir);
  EXPECT_EQ(rep.loaded.size(), 0u);
  EXPECT_EQ(rep.refused.size(), 2u);
  Got r = render(s, request());
  EXPECT_TRUE(r.status.ok()) << "the old avatar keeps serving: " << r.status.error_message();
  std::filesystem::remove(f);
  s.service->registry().reload(s.dir);
  expectCode(render(s, request()).status, grpc::StatusCode::NOT_FOUND, "avatar 'synth' not found");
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
  EXPECT_EQ(g.headers.size() + skipped, size_t(n)) << "every pose is either rendered or reported skipped";
  EXPECT_EQ(g.headers.back().pose_id(), uint64_t(100 + n - 1)) << "the newest pose is always rendered";
  EXPECT_LT(g.headers.size(), size_t(n)) << "the client outran the server, so some poses were skipped";
}

// Progressive live frames: a pose's preview comes first, at 1/preview_scale of the size with the camera
// scaled to it (explicit cameras keep their pixel centres), then its full frame once no newer pose
// is waiting; the full frame is the bytes of a plain Render. preview_scale above 8 is refused.
TEST(Service, LivePreviewThenFullFrame) {
  Server s({});
  auto q0 = request(32);
  auto* cam = q0.mutable_frame()->mutable_camera();
  cam->set_fx(60); cam->set_fy(60); cam->set_cx(15.5f); cam->set_cy(15.5f); cam->set_width(32); cam->set_height(32);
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
  for (size_t c = 0; c < a.channels.size(); ++c) EXPECT_EQ(a.channels[c].data, b.channels[c].data) << a.channels[c].name;
  grpc::ClientContext ctx2;
  auto rw2 = s.stub->RenderLive(&ctx2);
  q.set_preview_scale(9);
  ASSERT_TRUE(rw2->Write(q));
  rw2->WritesDone();
  expectCode(drain(rw2).status, grpc::StatusCode::INVALID_ARGUMENT, "preview_scale is 9");
}
