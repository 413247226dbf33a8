// The HTTP side port (hvr-server --http ADDR:PORT; off by default): /metrics (Prometheus text
// format), /healthz (the process serves) and /readyz (200 while serving, 503 while draining); with
// a render handler also the viewer page at / and its two endpoints, POST /v1/render (a
// RenderRequest in proto3 JSON in, the frame's bytes out) and GET /v1/avatars. Plain HTTP/1.1 on a
// small bounded thread pool with short timeouts, request bodies of at most 64 KiB and at most 4
// renders in flight through it (429 beyond); nothing a client sends is echoed here (the render
// handler's errors are the service's).
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <utility>
#include <vector>

namespace hvr::server {

struct HttpReply {
  int status = 200;
  std::string contentType, body;
  std::vector<std::pair<std::string, std::string>> headers;
};

class HttpSidePort {
 public:
  struct Handlers {
    std::function<std::string()> metrics;  // the Prometheus text
    std::function<bool()> ready;           // false while draining
    // POST /v1/render: the body and the Authorization header (empty when none); unset: no viewer.
    std::function<HttpReply(const std::string& body, const std::string& authorization)> render;
    std::function<HttpReply(const std::string& authorization)> avatars;  // GET /v1/avatars
    std::string page;                                                    // GET /: the viewer
  };
  // Binds host:port (port 0 = any free port); throws hvr::Error when it cannot.
  HttpSidePort(const std::string& hostPort, Handlers h);
  ~HttpSidePort();  // stops and joins
  int port() const { return port_; }

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
  int port_ = 0;
};

}  // namespace hvr::server
