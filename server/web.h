// The viewer's endpoints on the HTTP side port, as calls to the server's own gRPC service through
// an in-process channel: the same validation, admission queue, limits, authentication (the HTTP
// Authorization header becomes the call's metadata), logging and metrics as any gRPC client gets.
#pragma once

#include <grpcpp/channel.h>

#include <memory>
#include <string>

#include "server/http.h"

namespace hvr::server {

class WebBridge {
 public:
  // deadlineS: each render call's deadline (the server's default deadline).
  WebBridge(std::shared_ptr<grpc::Channel> inProcess, double deadlineS);
  ~WebBridge();
  // body: a hvr.v1.RenderRequest in proto3 JSON (unknown fields are errors). 200 with the frame's
  // bytes (image/png or image/x-exr) and x-hvr-* headers (render-ms, frame-state-ms, samples,
  // width, height, request-id), or the call's status as JSON {code, message} with the HTTP status
  // it maps to.
  HttpReply render(const std::string& body, const std::string& authorization);
  HttpReply avatars(const std::string& authorization);  // ListAvatars as proto3 JSON
  static const std::string& page();                     // the viewer (server/viewer/index.html)

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace hvr::server
