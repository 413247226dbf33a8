// Optional bearer-token authentication for hvr-server: tokens from a file (reloaded on SIGHUP),
// each naming a tenant with its own quotas. Without a token file every call is the anonymous tenant
// "".
//
// Token file: one tenant per line, `#` starts a comment:
//   NAME TOKEN [max_concurrent=N] [max_appearances=N]
// NAME: [A-Za-z0-9_.-]{1,64}; TOKEN: 16..256 printable non-space characters. Clients send
// `authorization: Bearer TOKEN` metadata.
#pragma once
#include <grpcpp/grpcpp.h>

#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <shared_mutex>
#include <string>
#include <vector>

namespace hvr::server {

struct Tenant {
  std::string name;        // "" = anonymous (authentication off)
  int maxConcurrent = 0;   // frames rendering or queued at once; 0 = only the server's limits
  int maxAppearances = 0;  // appearances stored; 0 = only the server's limit
};

class TokenStore {
 public:
  // Parses the file; on an error (naming the line) the previous tokens stay in force.
  void load(const std::string& path);
  bool enabled() const;
  size_t size() const;
  // The tenant of the call: OK (anonymous when authentication is off), or UNAUTHENTICATED.
  grpc::Status authenticate(const grpc::ServerContext* ctx, Tenant* out) const;

 private:
  mutable std::shared_mutex mu_;
  bool enabled_ = false;
  std::map<std::string, Tenant> byToken_;  // by the token's SHA-256 (auth.cpp: tokenDigest)
};

// TLS (mTLS with clientCaPath) server credentials that follow their files: gRPC's file watcher
// re-reads the key, the certificate chain and the client CA bundle every refreshSeconds and serves
// the new ones from then on when they changed (certificate rotation, e.g. cert-manager, without a
// restart); a half-written or mismatched pair keeps the previous one serving. The files are checked
// once here: errors name the file.
std::shared_ptr<grpc::ServerCredentials> tlsServerCredentials(const std::string& certPath,
                                                              const std::string& keyPath,
                                                              const std::string& clientCaPath,
                                                              unsigned refreshSeconds);

}  // namespace hvr::server
