// The HTTP side port (hvr-server --http ADDR:PORT; off by default): /metrics (Prometheus text format),
// /healthz (the process serves) and /readyz (200 while serving, 503 while draining). Plain HTTP/1.1 on a
// small bounded thread pool with short timeouts; nothing a client sends is echoed.
#pragma once

#include <functional>
#include <memory>
#include <string>

namespace hvr::server {

class HttpSidePort {
 public:
  struct Handlers {
    std::function<std::string()> metrics;  // the Prometheus text
    std::function<bool()> ready;           // false while draining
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
