// hvr-server: the gRPC render service.
#include <fcntl.h>
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/resource_quota.h>
#include <signal.h>
#include <unistd.h>
#include <CLI/CLI.hpp>

#include <cerrno>

#include <chrono>
#include <cstdio>
#include <thread>

#include "core/base/default_assets.h"
#include "core/base/error.h"
#include "core/base/version.h"
#include "core/geometry/camera.h"
#include "server/http.h"
#include "server/service.h"
#include "server/web.h"

namespace {
int gSignalPipe[2] = {-1, -1};
void onSignal(int sig) {
  const int saved = errno;
  const unsigned char b = static_cast<unsigned char>(sig);
  [[maybe_unused]] ssize_t n = write(gSignalPipe[1], &b, 1);  // async-signal-safe
  errno = saved;
}
}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"hvr-server: gRPC service rendering HandAvatar-style neural hand avatars"};
  app.set_version_flag("--version", "hvr-server " + hvr::versionString());
  app.option_defaults()->always_capture_default();  // --help shows every option's default
  std::string listen = "127.0.0.1:50051";
  hvr::server::ServerOptions opt;
  double grace = 30, drainDelay = 5, connectionIdle = 300;
  int maxThreads = 64, streamsPerConnection = 32;
  bool reflection = false;
  std::string tlsCert, tlsKey, tlsClientCa, tokensFile, healthListen, httpListen;
  app.add_option(
      "--listen", listen,
      "address:port to listen on (loopback by default; 0.0.0.0:PORT for every interface)");
  opt.avatarsDir = hvr::defaultAsset("avatars");
  app.add_option("--avatars", opt.avatarsDir,
                 "folder of *.avatar.safetensors (reloaded on SIGHUP); default: the shipped "
                 "avatars (the default avatar)")
      ->capture_default_str();
  app.add_option("--max-concurrent", opt.maxConcurrent,
                 "frames rendered at once (a slot per frame, not per stream)")
      ->check(CLI::Range(1, 1024));
  app.add_option("--max-queued", opt.maxQueued,
                 "frames waiting for a slot, served round-robin across clients; more are "
                 "RESOURCE_EXHAUSTED")
      ->check(CLI::Range(0, 100000));
  app.add_option("--queue-timeout", opt.queueTimeoutS, "seconds a frame may wait for a slot")
      ->check(CLI::Range(0.0, 3600.0));
  app.add_option("--threads-per-render", opt.threadsPerRender,
                 "worker threads per render (0 = all cores)")
      ->check(CLI::Range(0, 1024));
  app.add_option("--max-image-side", opt.maxImageSide, "largest width or height accepted")
      ->check(CLI::Range(8, hvr::kMaxImageSide));
  app.add_option("--max-frames", opt.maxFrames, "largest RenderSequence")
      ->check(CLI::Range(1, 1000000));
  app.add_option(
         "--default-deadline", opt.defaultDeadlineS,
         "seconds a Render or a whole RenderSequence may take when the client sets no deadline")
      ->check(CLI::Range(0.1, 86400.0));
  app.add_option("--max-streams", opt.maxStreams,
                 "RenderSequence and RenderLive calls open at once")
      ->check(CLI::Range(1, 100000));
  app.add_option("--stream-idle-timeout", opt.streamIdleS,
                 "seconds RenderLive waits for the first or the next pose")
      ->check(CLI::Range(0.1, 86400.0));
  app.add_option("--max-call", opt.maxCallS,
                 "seconds any call may last, whatever deadline the client set")
      ->check(CLI::Range(1.0, 7 * 86400.0));
  app.add_option("--max-appearances", opt.maxAppearances, "appearances stored")
      ->check(CLI::Range(0, 10000000));
  app.add_option("--max-threads", maxThreads, "gRPC server threads (every open call holds one)")
      ->check(CLI::Range(4, 100000));
  app.add_option("--max-streams-per-connection", streamsPerConnection,
                 "HTTP/2 streams a client connection may open at once")
      ->check(CLI::Range(1, 100000));
  app.add_option("--max-connection-idle", connectionIdle,
                 "seconds before a connection without calls is closed")
      ->check(CLI::Range(1.0, 86400.0));
  app.add_option("--grace", grace, "seconds in-flight renders may finish after SIGTERM")
      ->check(CLI::Range(0.0, 3600.0));
  app.add_option("--drain-delay", drainDelay,
                 "seconds health reports NOT_SERVING (and calls in flight go on) before the "
                 "listener closes")
      ->check(CLI::Range(0.0, 3600.0));
  app.add_option("--tls-cert", tlsCert, "PEM certificate chain: serve TLS (with --tls-key)")
      ->check(CLI::ExistingFile);
  app.add_option("--tls-key", tlsKey, "PEM private key of --tls-cert")->check(CLI::ExistingFile);
  app.add_option("--tls-client-ca", tlsClientCa,
                 "PEM CA bundle: require and verify client certificates (mTLS)")
      ->check(CLI::ExistingFile);
  unsigned tlsRefresh = 60;
  app.add_option("--tls-refresh", tlsRefresh,
                 "seconds between checks of the TLS files: rotated certificates are served without "
                 "a restart")
      ->check(CLI::Range(1u, 86400u));
  app.add_option("--tokens", tokensFile,
                 "bearer-token file (NAME TOKEN [max_concurrent=N] [max_appearances=N] per line; "
                 "reloaded on SIGHUP)")
      ->check(CLI::ExistingFile);
  app.add_option("--health-listen", healthListen,
                 "also serve grpc.health.v1 alone, in plaintext, on this address (for probes that "
                 "cannot speak TLS, e.g. Kubernetes)");
  app.add_option("--http", httpListen,
                 "HTTP side port HOST:PORT (off by default): /metrics (Prometheus text), /healthz, "
                 "/readyz (503 while draining)");
  app.add_flag("--reflection", reflection,
               "serve gRPC server reflection (for grpcurl and similar tools)");
  app.add_flag("--quiet", opt.quiet, "no per-request log lines");
  CLI11_PARSE(app, argc, argv);

  // Signals go through a self-pipe: the handler (on whichever thread the kernel picks) writes the
  // signal number, the main loop reads it. Masks alone are not enough: a library thread started by
  // a static initializer, before main, has none blocked, and a SIGHUP sent while the main thread
  // was busy reloading was delivered to it and killed the server (found by tools/loadtest.py's
  // SIGHUP storm).
  if (pipe2(gSignalPipe, O_CLOEXEC) != 0) {
    std::perror("hvr-server: pipe");
    return 1;
  }
  struct sigaction sa {};
  sa.sa_handler = onSignal;
  sigemptyset(&sa.sa_mask);
  sa.sa_flags = SA_RESTART;
  for (int sig : {SIGTERM, SIGINT, SIGHUP}) sigaction(sig, &sa, nullptr);

  auto reg = std::make_shared<hvr::server::AvatarRegistry>();
  auto rep = reg->reload(opt.avatarsDir);
  auto warnUnverified = [](const hvr::server::AvatarRegistry::Report& r) {
    for (auto& f : r.unverified)
      std::fprintf(stderr,
                   "hvr-server: warning: %s has no integrity digest (corruption cannot be "
                   "detected; write it again with hvr)\n",
                   f.c_str());
  };
  for (auto& r : rep.refused) std::fprintf(stderr, "hvr-server: refused %s\n", r.c_str());
  warnUnverified(rep);
  auto servedNames = [&reg] {
    std::string s;
    for (auto& n : reg->names()) s += (s.empty() ? "" : ", ") + n;
    return s.empty() ? std::string("none") : s;
  };
  std::fprintf(stderr, "hvr-server: %s; %zu avatar(s) from %s: %s\n", hvr::versionString().c_str(),
               rep.loaded.size(), opt.avatarsDir.c_str(), servedNames().c_str());
  auto tokens = std::make_shared<hvr::server::TokenStore>();
  if (!tokensFile.empty()) {
    try {
      tokens->load(tokensFile);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "hvr-server: %s\n", e.what());
      return 1;
    }
    std::fprintf(
        stderr,
        "hvr-server: %zu token(s) from %s: every call needs 'authorization: Bearer TOKEN'\n",
        tokens->size(), tokensFile.c_str());
  }
  std::shared_ptr<grpc::ServerCredentials> creds = grpc::InsecureServerCredentials();
  if (!tlsCert.empty() || !tlsKey.empty() || !tlsClientCa.empty()) {
    if (tlsCert.empty() || tlsKey.empty()) {
      std::fprintf(
          stderr,
          "hvr-server: --tls-cert and --tls-key go together (and --tls-client-ca needs both)\n");
      return 1;
    }
    try {
      creds = hvr::server::tlsServerCredentials(tlsCert, tlsKey, tlsClientCa, tlsRefresh);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "hvr-server: %s\n", e.what());
      return 1;
    }
  } else if (listen.rfind("127.", 0) != 0 && listen.rfind("localhost:", 0) != 0 &&
             listen.rfind("[::1]", 0) != 0) {
    std::fprintf(stderr,
                 "hvr-server: warning: plaintext on %s (no --tls-cert/--tls-key): only for a "
                 "trusted network\n",
                 listen.c_str());
  }
  hvr::server::HandRendererService service(opt, reg, tokens);
  grpc::EnableDefaultHealthCheckService(true);
  if (reflection) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder b;
  int port = 0;
  b.AddListeningPort(listen, creds, &port);
  b.RegisterService(&service);
  b.SetMaxReceiveMessageSize(16 << 20);
  // Resources a client controls are bounded: threads (each open call holds one), streams per
  // connection, idle connections, and how often a client may ping.
  grpc::ResourceQuota quota("hvr-server");
  quota.SetMaxThreads(maxThreads);
  b.SetResourceQuota(quota);
  b.AddChannelArgument(GRPC_ARG_MAX_CONCURRENT_STREAMS, streamsPerConnection);
  b.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_IDLE_MS, int(connectionIdle * 1000));
  b.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, 60000);
  b.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, 20000);
  b.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10000);
  b.AddChannelArgument(GRPC_ARG_HTTP2_MAX_PING_STRIKES, 2);
  std::unique_ptr<grpc::Server> server = b.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "hvr-server: cannot listen on %s\n", listen.c_str());
    return 1;
  }
  // Plaintext health-only port: a second server with nothing but the health service; it follows the
  // main server's status (NOT_SERVING during the drain).
  std::unique_ptr<grpc::Server> healthServer;
  int healthPort = 0;
  if (!healthListen.empty()) {
    grpc::ServerBuilder hb;
    int hport = 0;
    hb.AddListeningPort(healthListen, grpc::InsecureServerCredentials(), &hport);
    grpc::ResourceQuota healthQuota("hvr-health");
    healthQuota.SetMaxThreads(8);
    hb.SetResourceQuota(healthQuota);
    healthServer = hb.BuildAndStart();
    if (!healthServer || hport == 0) {
      std::fprintf(stderr, "hvr-server: cannot listen on %s (--health-listen)\n",
                   healthListen.c_str());
      return 1;
    }
    healthServer->GetHealthCheckService()->SetServingStatus(true);
    healthPort = hport;
  }
  std::unique_ptr<hvr::server::WebBridge> web;
  std::unique_ptr<hvr::server::HttpSidePort> http;
  if (!httpListen.empty()) {
    try {
      // The viewer's endpoints call this server's own service through an in-process channel.
      web = std::make_unique<hvr::server::WebBridge>(
          server->InProcessChannel(grpc::ChannelArguments()), opt.defaultDeadlineS);
      hvr::server::HttpSidePort::Handlers h;
      h.metrics = [&service] { return service.prometheus(); };
      h.ready = [&service] { return !service.draining(); };
      h.render = [w = web.get()](const std::string& body, const std::string& auth) {
        return w->render(body, auth);
      };
      h.avatars = [w = web.get()](const std::string& auth) { return w->avatars(auth); };
      h.page = hvr::server::WebBridge::page();
      http = std::make_unique<hvr::server::HttpSidePort>(httpListen, std::move(h));
    } catch (const std::exception& e) {
      std::fprintf(stderr, "hvr-server: %s\n", e.what());
      return 1;
    }
  }
  server->GetHealthCheckService()->SetServingStatus(true);
  std::fprintf(stderr,
               "hvr-server: listening on %s (port %d%s), %d concurrent renders, %d queued, %d "
               "streams, %d threads%s\n",
               listen.c_str(), port,
               tlsCert.empty()       ? ""
               : tlsClientCa.empty() ? ", TLS"
                                     : ", mTLS",
               opt.maxConcurrent, opt.maxQueued, opt.maxStreams, maxThreads,
               reflection ? ", reflection on" : "");
  if (healthServer)
    std::fprintf(stderr, "hvr-server: health only, plaintext, on %s (health port %d)\n",
                 healthListen.c_str(), healthPort);
  if (http)
    std::fprintf(
        stderr,
        "hvr-server: HTTP /metrics /healthz /readyz and the viewer on %s (http port %d): "
        "http://%s/\n",
        httpListen.c_str(), http->port(),
        (httpListen.substr(0, httpListen.rfind(':')) + ":" + std::to_string(http->port())).c_str());
  std::fflush(stderr);
  while (true) {
    unsigned char b = 0;
    const ssize_t got = read(gSignalPipe[0], &b, 1);
    if (got < 0 && errno == EINTR) continue;
    if (got != 1) break;
    const int sig = b;
    if (sig == SIGHUP) {
      auto r = reg->reload(opt.avatarsDir);
      for (auto& x : r.refused)
        std::fprintf(stderr, "hvr-server: reload refused %s (the old avatar keeps serving)\n",
                     x.c_str());
      warnUnverified(r);
      std::fprintf(stderr, "hvr-server: reloaded %zu avatar(s), %zu unchanged; serving: %s\n",
                   r.loaded.size(), r.unchanged.size(), servedNames().c_str());
      if (!tokensFile.empty()) {
        try {
          tokens->load(tokensFile);
          std::fprintf(stderr, "hvr-server: reloaded %zu token(s)\n", tokens->size());
        } catch (const std::exception& e) {
          std::fprintf(stderr,
                       "hvr-server: reload refused the tokens (the old ones stay in force): %s\n",
                       e.what());
        }
      }
      continue;
    }
    // Drain: health turns NOT_SERVING first while the listener stays open (readiness probes and
    // load balancers see it; in-flight calls go on), new renders get UNAVAILABLE; the listener
    // closes after the drain delay once nothing is in flight, or when the grace period ends.
    const auto t0 = std::chrono::steady_clock::now();
    const auto end = t0 + std::chrono::milliseconds(int64_t(grace * 1000));
    std::fprintf(stderr, "hvr-server: signal %d: draining (health NOT_SERVING, grace %.0f s)\n",
                 sig, grace);
    std::fflush(stderr);
    server->GetHealthCheckService()->SetServingStatus(false);
    if (healthServer) healthServer->GetHealthCheckService()->SetServingStatus(false);
    service.drain();
    while (std::chrono::steady_clock::now() < end) {
      const bool idle =
          service.inFlight() == 0 && service.queued() == 0 && service.openStreams() == 0;
      if (idle && std::chrono::steady_clock::now() - t0 >=
                      std::chrono::milliseconds(int64_t(drainDelay * 1000)))
        break;
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    const auto left = std::max(end - std::chrono::steady_clock::now(),
                               std::chrono::steady_clock::duration(std::chrono::milliseconds(100)));
    server->Shutdown(std::chrono::system_clock::now() +
                     std::chrono::duration_cast<std::chrono::milliseconds>(left));
    break;
  }
  server->Wait();
  http.reset();
  web.reset();
  if (healthServer)
    healthServer->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
  std::fprintf(stderr, "hvr-server: stopped\n");
  return 0;
}
