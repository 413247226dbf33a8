#include "server/http.h"

#include <httplib.h>

#include <thread>

#include "core/error.h"

namespace hvr::server {

struct HttpSidePort::Impl {
  httplib::Server srv;
  std::thread thread;
};

HttpSidePort::HttpSidePort(const std::string& hostPort, Handlers h) : impl_(std::make_unique<Impl>()) {
  const size_t colon = hostPort.rfind(':');
  if (colon == std::string::npos) fail("--http is '", hostPort, "', expected HOST:PORT");
  std::string host = hostPort.substr(0, colon);
  if (host.size() > 1 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  int port = 0;
  try {
    port = std::stoi(hostPort.substr(colon + 1));
  } catch (...) {
    fail("--http is '", hostPort, "', expected HOST:PORT with a numeric port");
  }
  if (port < 0 || port > 65535) fail("--http port ", port, " outside 0..65535");
  httplib::Server& s = impl_->srv;
  s.new_task_queue = [] { return new httplib::ThreadPool(4); };  // scrapes and probes only
  s.set_read_timeout(5, 0);
  s.set_write_timeout(5, 0);
  s.set_idle_interval(0, 100000);
  s.set_keep_alive_max_count(100);
  s.set_keep_alive_timeout(5);
  s.set_payload_max_length(4096);
  s.Get("/metrics", [m = h.metrics](const httplib::Request&, httplib::Response& r) {
    r.set_content(m(), "text/plain; version=0.0.4; charset=utf-8");
  });
  s.Get("/healthz", [](const httplib::Request&, httplib::Response& r) { r.set_content("ok\n", "text/plain"); });
  s.Get("/readyz", [ready = h.ready](const httplib::Request&, httplib::Response& r) {
    const bool ok = ready();
    r.status = ok ? 200 : 503;
    r.set_content(ok ? "ready\n" : "draining\n", "text/plain");
  });
  if (port == 0) {
    port = s.bind_to_any_port(host);
    if (port <= 0) fail("--http: cannot listen on ", host);
  } else if (!s.bind_to_port(host, port)) {
    fail("--http: cannot listen on ", hostPort);
  }
  port_ = port;
  impl_->thread = std::thread([this] { impl_->srv.listen_after_bind(); });
}

HttpSidePort::~HttpSidePort() {
  impl_->srv.stop();
  if (impl_->thread.joinable()) impl_->thread.join();
}

}  // namespace hvr::server
