// Internal to server/: what every hvr-server handler shares - the call's log record, the count of
// open streams, the exception guard (nothing escapes a handler: out of memory is
// RESOURCE_EXHAUSTED, an input error INVALID_ARGUMENT naming the field, anything else INTERNAL) and
// the tenant prologue.
#pragma once
#include <grpcpp/grpcpp.h>

#include <atomic>
#include <chrono>
#include <new>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "core/base/error.h"
#include "proto/request.h"
#include "server/auth.h"
#include "server/service.h"

namespace hvr::server {

using grpc::Status;
using grpc::StatusCode;

// One call's log record: one structured line at the end (key=value, client values escaped and cut).
struct HandRendererService::Call {
  Call(uint64_t i, std::string r, std::string p, std::string a)
      : id(i), rpc(std::move(r)), peer(std::move(p)), avatar(std::move(a)) {}
  uint64_t id = 0;
  std::string rpc, peer, avatar;
  std::vector<std::pair<std::string, std::string>> fields;  // extra key=value (values already safe)
  std::chrono::steady_clock::time_point t0 = std::chrono::steady_clock::now();
  int64_t samples = 0;
  double queueMs = 0;
};

// Counts open streaming calls; `ok` is false when the cap was reached (the count is then not
// taken).
struct StreamSlot {
  std::atomic<int>* n;
  bool ok;
  StreamSlot(std::atomic<int>* c, int max) : n(c) {
    ok = ++*n <= max;
    if (!ok) --*n;
  }
  ~StreamSlot() {
    if (ok) --*n;
  }
};

inline Status streamsExhausted(int max) {
  return Status(
      StatusCode::RESOURCE_EXHAUSTED,
      "server busy: " + std::to_string(max) + " streaming calls open (max streams); retry later");
}

// The client's key for fair queueing: its connection (address and port).
inline std::string clientKey(grpc::ServerContext* ctx) { return ctx->peer(); }

// Runs a handler body; nothing escapes: out of memory is RESOURCE_EXHAUSTED, any other exception
// INTERNAL.
template <typename F>
Status guarded(F&& f) {
  try {
    return f();
  } catch (const std::bad_alloc&) {
    return Status(StatusCode::RESOURCE_EXHAUSTED,
                  "out of memory on the server; retry with a smaller request");
  } catch (const std::exception& e) {
    return Status(StatusCode::INTERNAL, "internal error: " + api::echo(e.what()));
  } catch (...) {
    return Status(StatusCode::INTERNAL, "internal error (unknown exception)");
  }
}

// A handler body run for the caller's tenant (UNAUTHENTICATED before any work when tokens are on).
template <typename F>
Status asTenant(const TokenStore& tokens, grpc::ServerContext* ctx, F&& f) {
  return guarded([&] {
    Tenant t;
    if (Status e = tokens.authenticate(ctx, &t); !e.ok()) return e;
    return f(t);
  });
}

// hvr::Error is the input's fault (a message naming the field); anything else is the server's.
inline Status fromException(const char* stage) {
  try {
    throw;
  } catch (const hvr::Error& e) {
    return Status(StatusCode::INVALID_ARGUMENT, std::string(stage) + ": " + e.what());
  } catch (const std::bad_alloc&) {
    return Status(
        StatusCode::RESOURCE_EXHAUSTED,
        std::string(stage) + ": out of memory on the server; retry with a smaller request");
  } catch (const std::exception& e) {
    return Status(StatusCode::INTERNAL,
                  std::string(stage) + ": internal error: " + api::echo(e.what()));
  }
}

// Streams bytes as Chunk messages of at most `chunk` bytes (0 = 1 MiB; at least one chunk, also for
// no bytes): the header on the first, offsets, `last` on the last; a frame's chunks carry its
// index.
template <typename Chunk, typename W, typename Header, typename Bytes>
inline bool writeChunks(W* w, const Header& h, const Bytes& bytes, uint32_t chunk) {
  if (chunk == 0) chunk = 1u << 20;
  size_t off = 0;
  do {
    Chunk c;
    if (off == 0) *c.mutable_header() = h;
    if constexpr (std::is_same_v<Chunk, hvr::v1::FrameChunk>) c.set_index(h.index());
    const size_t n = std::min<size_t>(chunk, bytes.size() - off);
    c.set_offset(off);
    c.set_data(bytes.data() + off, n);
    off += n;
    c.set_last(off >= bytes.size());
    if (!w->Write(c)) return false;
  } while (off < bytes.size());
  return true;
}

template <typename W>
bool HandRendererService::stream(W* w, const hvr::v1::FrameHeader& h,
                                 const std::vector<uint8_t>& bytes, uint32_t chunk) {
  return writeChunks<hvr::v1::FrameChunk>(w, h, bytes, chunk);
}

template <typename F>
grpc::Status HandRendererService::handled(grpc::ServerContext* ctx, const char* rpc,
                                          const std::string& avatar, F&& body) {
  Call call{++requestId_, rpc, ctx->peer(), avatar};
  ctx->AddInitialMetadata("hvr-request-id", std::to_string(call.id));
  Status s = guarded([&]() -> Status {
    Tenant tenant;
    if (Status e = authenticate(ctx, &tenant, call); !e.ok()) return e;
    if (draining_)
      return Status(StatusCode::UNAVAILABLE, "server is shutting down; retry on another replica");
    return body(tenant, call);
  });
  log(call, s);
  return s;
}

}  // namespace hvr::server
