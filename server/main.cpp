// hvr-server: the gRPC render service.
#include <CLI/CLI.hpp>
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <signal.h>

#include <chrono>
#include <cstdio>
#include <thread>

#include "core/camera.h"
#include "server/service.h"

int main(int argc, char** argv) {
  CLI::App app{"hvr-server: gRPC service rendering HandAvatar-style neural hand avatars"};
  std::string listen = "0.0.0.0:50051";
  hvr::server::ServerOptions opt;
  double grace = 30;
  app.add_option("--listen", listen, "address:port to listen on");
  app.add_option("--avatars", opt.avatarsDir, "folder of *.avatar.safetensors (reloaded on SIGHUP)")->required();
  app.add_option("--max-concurrent", opt.maxConcurrent, "renders in flight; more are RESOURCE_EXHAUSTED")->check(CLI::Range(1, 1024));
  app.add_option("--threads-per-render", opt.threadsPerRender, "worker threads per render (0 = all cores)")->check(CLI::Range(0, 1024));
  app.add_option("--max-image-side", opt.maxImageSide, "largest width or height accepted")->check(CLI::Range(8, hvr::kMaxImageSide));
  app.add_option("--max-frames", opt.maxFrames, "largest RenderSequence")->check(CLI::Range(1, 1000000));
  app.add_option("--default-deadline", opt.defaultDeadlineS, "seconds a render may take when the client sets no deadline")->check(CLI::Range(0.1, 86400.0));
  app.add_option("--grace", grace, "seconds in-flight renders may finish after SIGTERM")->check(CLI::Range(0.0, 3600.0));
  app.add_flag("--quiet", opt.quiet, "no per-request log lines");
  CLI11_PARSE(app, argc, argv);

  // Signals are taken by one thread with sigwait; every other thread (gRPC, TBB) has them blocked.
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGTERM);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &set, nullptr);

  auto reg = std::make_shared<hvr::server::AvatarRegistry>();
  auto rep = reg->reload(opt.avatarsDir);
  for (auto& r : rep.refused) std::fprintf(stderr, "hvr-server: refused %s\n", r.c_str());
  std::fprintf(stderr, "hvr-server: %zu avatar(s) from %s\n", rep.loaded.size(), opt.avatarsDir.c_str());
  hvr::server::HandRendererService service(opt, reg);
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder b;
  int port = 0;
  b.AddListeningPort(listen, grpc::InsecureServerCredentials(), &port);
  b.RegisterService(&service);
  b.SetMaxReceiveMessageSize(16 << 20);
  std::unique_ptr<grpc::Server> server = b.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "hvr-server: cannot listen on %s\n", listen.c_str());
    return 1;
  }
  server->GetHealthCheckService()->SetServingStatus(true);
  std::fprintf(stderr, "hvr-server: listening on %s (port %d), max %d concurrent renders\n", listen.c_str(), port, opt.maxConcurrent);
  std::fflush(stderr);
  while (true) {
    int sig = 0;
    sigwait(&set, &sig);
    if (sig == SIGHUP) {
      auto r = reg->reload(opt.avatarsDir);
      for (auto& x : r.refused) std::fprintf(stderr, "hvr-server: reload refused %s (the old avatar keeps serving)\n", x.c_str());
      std::fprintf(stderr, "hvr-server: reloaded %zu avatar(s)\n", r.loaded.size());
      continue;
    }
    std::fprintf(stderr, "hvr-server: signal %d: draining (grace %.0f s)\n", sig, grace);
    server->GetHealthCheckService()->SetServingStatus(false);
    service.drain();
    server->Shutdown(std::chrono::system_clock::now() + std::chrono::milliseconds(int64_t(grace * 1000)));
    break;
  }
  server->Wait();
  std::fprintf(stderr, "hvr-server: stopped\n");
  return 0;
}
