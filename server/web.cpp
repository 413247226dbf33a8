#include "server/web.h"

#include <google/protobuf/util/json_util.h>
#include <grpcpp/client_context.h>

#include <chrono>

#include <nlohmann/json.hpp>

#include "hvr/v1/hvr.grpc.pb.h"
#include "proto/edit.h"
#include "proto/status.h"

namespace hvr::server {

namespace pb = hvr::v1;

extern const char* const kViewerPage;  // generated from server/viewer/index.html

struct WebBridge::Impl {
  std::unique_ptr<pb::HandRenderer::Stub> stub;
  double deadlineS;
};

namespace {

int httpStatus(grpc::StatusCode c) {
  switch (c) {
    case grpc::StatusCode::OK: return 200;
    case grpc::StatusCode::INVALID_ARGUMENT:
    case grpc::StatusCode::FAILED_PRECONDITION:
    case grpc::StatusCode::OUT_OF_RANGE: return 400;
    case grpc::StatusCode::UNAUTHENTICATED: return 401;
    case grpc::StatusCode::PERMISSION_DENIED: return 403;
    case grpc::StatusCode::NOT_FOUND: return 404;
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return 429;
    case grpc::StatusCode::CANCELLED: return 499;
    case grpc::StatusCode::UNAVAILABLE: return 503;
    case grpc::StatusCode::DEADLINE_EXCEEDED: return 504;
    default: return 500;
  }
}

HttpReply error(grpc::StatusCode code, const std::string& message) {
  const int c = int(code);
  HttpReply r;
  r.status = httpStatus(code);
  r.contentType = "application/json";
  // (invalid UTF-8 in a message is replaced, not thrown on)
  r.body = nlohmann::json{{"code", api::statusCodeName(c)}, {"message", message}}.dump(
      -1, ' ', false, nlohmann::json::error_handler_t::replace);
  return r;
}

void authorize(grpc::ClientContext* ctx, const std::string& authorization) {
  if (!authorization.empty()) ctx->AddMetadata("authorization", authorization.substr(0, 4096));
}

std::string number(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.3f", v);
  return buf;
}

}  // namespace

WebBridge::WebBridge(std::shared_ptr<grpc::Channel> inProcess, double deadlineS)
    : impl_(std::make_unique<Impl>()) {
  impl_->stub = pb::HandRenderer::NewStub(std::move(inProcess));
  impl_->deadlineS = deadlineS;
}

WebBridge::~WebBridge() = default;

const std::string& WebBridge::page() {
  static const std::string p(kViewerPage);
  return p;
}

HttpReply WebBridge::render(const std::string& body, const std::string& authorization) {
  pb::RenderRequest q;
  google::protobuf::util::JsonParseOptions po;
  po.ignore_unknown_fields = false;
  const auto st = google::protobuf::util::JsonStringToMessage(body, &q, po);
  if (!st.ok())
    return error(grpc::StatusCode::INVALID_ARGUMENT,
                 "the body is not a hvr.v1.RenderRequest in proto3 JSON: " +
                     api::echo(std::string(st.message()), 200));
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() +
                   std::chrono::milliseconds(int64_t(impl_->deadlineS * 1000)));
  authorize(&ctx, authorization);
  auto reader = impl_->stub->Render(&ctx, q);
  pb::FrameChunk c;
  pb::FrameHeader h;
  std::string bytes;
  while (reader->Read(&c)) {
    if (c.has_header()) h = c.header();
    bytes += c.data();
  }
  const grpc::Status s = reader->Finish();
  if (!s.ok()) return error(s.error_code(), s.error_message());
  HttpReply r;
  r.contentType = h.encoding() == "ENCODING_PNG" ? "image/png" : "image/x-exr";
  r.body = std::move(bytes);
  r.headers = {{"x-hvr-render-ms", number(h.render_ms())},
               {"x-hvr-frame-state-ms", number(h.frame_state_ms())},
               {"x-hvr-samples", std::to_string(h.samples())},
               {"x-hvr-width", std::to_string(h.width())},
               {"x-hvr-height", std::to_string(h.height())},
               {"cache-control", "no-store"}};
  const auto& md = ctx.GetServerInitialMetadata();
  if (auto it = md.find("hvr-request-id"); it != md.end())
    r.headers.push_back({"x-hvr-request-id", std::string(it->second.data(), it->second.size())});
  return r;
}

HttpReply WebBridge::avatars(const std::string& authorization) {
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
  authorize(&ctx, authorization);
  pb::ListAvatarsResponse a;
  const grpc::Status s = impl_->stub->ListAvatars(&ctx, pb::ListAvatarsRequest(), &a);
  if (!s.ok()) return error(s.error_code(), s.error_message());
  HttpReply r;
  r.contentType = "application/json";
  (void)google::protobuf::util::MessageToJsonString(a, &r.body);
  return r;
}

}  // namespace hvr::server
