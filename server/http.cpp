#include "server/http.h"

#include <httplib.h>

#include <atomic>
#include <thread>

#include "core/base/error.h"

namespace hvr::server {

struct HttpSidePort::Impl {
  httplib::Server srv;
  std::thread thread;
  std::atomic<int> rendering{0};
};

namespace {

constexpr int kMaxRendering = 4;  // renders in flight through this port (the pool has 8 threads)

void send(const HttpReply& x, httplib::Response& r) {
  r.status = x.status;
  for (const auto& [k, v] : x.headers) r.set_header(k, v);
  r.set_content(x.body, x.contentType);
}

}  // namespace

HttpSidePort::HttpSidePort(const std::string& hostPort, Handlers h)
    : impl_(std::make_unique<Impl>()) {
  const size_t colon = hostPort.rfind(':');
  if (colon == std::string::npos) fail("--http is '", hostPort, "', expected HOST:PORT");
  std::string host = hostPort.substr(0, colon);
  if (host.size() > 1 && host.front() == '[' && host.back() == ']')
    host = host.substr(1, host.size() - 2);
  int port = 0;
  try {
    port = std::stoi(hostPort.substr(colon + 1));
  } catch (...) {
    fail("--http is '", hostPort, "', expected HOST:PORT with a numeric port");
  }
  if (port < 0 || port > 65535) fail("--http port ", port, " outside 0..65535");
  httplib::Server& s = impl_->srv;
  s.new_task_queue = [] {
    return new httplib::ThreadPool(8);
  };  // scrapes, probes, at most 4 viewer renders
  s.set_read_timeout(5, 0);
  s.set_write_timeout(5, 0);
  s.set_idle_interval(0, 100000);
  s.set_keep_alive_max_count(100);
  s.set_keep_alive_timeout(5);
  s.set_payload_max_length(64 << 10);
  s.Get("/metrics", [m = h.metrics](const httplib::Request&, httplib::Response& r) {
    r.set_content(m(), "text/plain; version=0.0.4; charset=utf-8");
  });
  s.Get("/healthz",
        [](const httplib::Request&, httplib::Response& r) { r.set_content("ok\n", "text/plain"); });
  s.Get("/readyz", [ready = h.ready](const httplib::Request&, httplib::Response& r) {
    const bool ok = ready();
    r.status = ok ? 200 : 503;
    r.set_content(ok ? "ready\n" : "draining\n", "text/plain");
  });
  if (h.render) {
    s.Get("/", [page = h.page](const httplib::Request&, httplib::Response& r) {
      r.set_content(page, "text/html; charset=utf-8");
    });
    s.Post("/v1/render", [impl = impl_.get(), render = h.render](const httplib::Request& q,
                                                                 httplib::Response& r) {
      if (impl->rendering.fetch_add(1) >= kMaxRendering) {
        impl->rendering.fetch_sub(1);
        r.status = 429;
        r.set_content("{\"code\":\"RESOURCE_EXHAUSTED\",\"message\":\"" +
                          std::to_string(kMaxRendering) +
                          " renders are in flight through the HTTP port; retry when one returns\"}",
                      "application/json");
        return;
      }
      struct Done {
        std::atomic<int>& n;
        ~Done() { n.fetch_sub(1); }
      } done{impl->rendering};
      send(render(q.body, q.get_header_value("Authorization")), r);
    });
    s.Get("/v1/avatars", [avatars = h.avatars](const httplib::Request& q, httplib::Response& r) {
      send(avatars(q.get_header_value("Authorization")), r);
    });
  }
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
