#include "server/auth.h"

#include <openssl/crypto.h>
#include <openssl/evp.h>

#include <grpcpp/security/server_credentials.h>
#include <grpcpp/security/tls_certificate_provider.h>
#include <grpcpp/security/tls_credentials_options.h>

#include <algorithm>
#include <fstream>
#include <set>
#include <sstream>

#include "core/base/error.h"

namespace hvr::server {

using grpc::Status;
using grpc::StatusCode;

namespace {
bool validName(const std::string& s) {
  if (s.empty() || s.size() > 64) return false;
  for (char c : s)
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '-'))
      return false;
  return true;
}
bool validToken(const std::string& s) {
  if (s.size() < 16 || s.size() > 256) return false;
  for (char c : s)
    if (c <= ' ' || c > '~') return false;
  return true;
}
// Tokens are kept and looked up as their SHA-256: the lookup's timing depends on digests, which a
// client cannot steer toward a valid token's, not on how many leading characters of a guess are
// right; the plaintext tokens are not kept in memory.
std::string tokenDigest(const std::string& token) {
  unsigned char d[EVP_MAX_MD_SIZE];
  unsigned int n = 0;
  if (EVP_Digest(token.data(), token.size(), d, &n, EVP_sha256(), nullptr) != 1 || n != 32)
    fail("tokens: SHA-256 failed");
  return std::string(reinterpret_cast<const char*>(d), n);
}
}  // namespace

void TokenStore::load(const std::string& path) {
  std::ifstream f(path);
  if (!f) fail("tokens: cannot open '", path, "'");
  std::map<std::string, Tenant> next;
  std::set<std::string> names;
  std::string line;
  int lineNo = 0;
  while (std::getline(f, line)) {
    ++lineNo;
    if (auto h = line.find('#'); h != std::string::npos) line.resize(h);
    std::istringstream in(line);
    std::string name, token, opt;
    if (!(in >> name)) continue;
    if (!(in >> token))
      fail("tokens '", path, "' line ", lineNo,
           ": expected NAME TOKEN [max_concurrent=N] [max_appearances=N]");
    if (!validName(name))
      fail("tokens '", path, "' line ", lineNo, ": tenant name must be 1..64 of [A-Za-z0-9_.-]");
    if (!validToken(token))
      fail("tokens '", path, "' line ", lineNo,
           ": token must be 16..256 printable characters without spaces");
    Tenant t;
    t.name = name;
    while (in >> opt) {
      const auto eq = opt.find('=');
      const std::string k = opt.substr(0, eq);
      int v = -1;
      try {
        v = eq == std::string::npos ? -1 : std::stoi(opt.substr(eq + 1));
      } catch (const std::exception&) {}
      if (v < 0 || v > 1000000)
        fail("tokens '", path, "' line ", lineNo, ": option '", opt, "' needs a value 0..1000000");
      if (k == "max_concurrent")
        t.maxConcurrent = v;
      else if (k == "max_appearances")
        t.maxAppearances = v;
      else
        fail("tokens '", path, "' line ", lineNo, ": unknown option '", k,
             "' (max_concurrent, max_appearances)");
    }
    if (!names.insert(name).second)
      fail("tokens '", path, "' line ", lineNo, ": tenant '", name, "' appears twice");
    const std::string key = tokenDigest(token);
    if (next.count(key))
      fail("tokens '", path, "' line ", lineNo, ": token of '", name,
           "' is already used by another tenant");
    next[key] = t;
  }
  if (next.empty())
    fail("tokens '", path, "': no tokens (an empty file would lock every client out)");
  std::unique_lock lock(mu_);
  byToken_.swap(next);
  enabled_ = true;
}

bool TokenStore::enabled() const {
  std::shared_lock lock(mu_);
  return enabled_;
}

size_t TokenStore::size() const {
  std::shared_lock lock(mu_);
  return byToken_.size();
}

Status TokenStore::authenticate(const grpc::ServerContext* ctx, Tenant* out) const {
  std::shared_lock lock(mu_);
  if (!enabled_) {
    *out = Tenant{};
    return Status::OK;
  }
  const auto& md = ctx->client_metadata();
  auto it = md.find("authorization");
  if (it == md.end())
    return Status(StatusCode::UNAUTHENTICATED,
                  "this server needs a token: send 'authorization: Bearer TOKEN' metadata");
  const std::string v(it->second.data(), it->second.size());
  const std::string prefix = "Bearer ";
  if (v.compare(0, prefix.size(), prefix) != 0)
    return Status(StatusCode::UNAUTHENTICATED, "authorization metadata must be 'Bearer TOKEN'");
  const std::string d = tokenDigest(v.substr(prefix.size()));
  auto t = byToken_.find(d);
  if (t == byToken_.end() || CRYPTO_memcmp(t->first.data(), d.data(), d.size()) != 0)
    return Status(StatusCode::UNAUTHENTICATED, "unknown token");
  *out = t->second;
  return Status::OK;
}

std::shared_ptr<grpc::ServerCredentials> tlsServerCredentials(const std::string& certPath,
                                                              const std::string& keyPath,
                                                              const std::string& clientCaPath,
                                                              unsigned refreshSeconds) {
  for (const std::string* p : {&certPath, &keyPath, &clientCaPath}) {
    if (p->empty()) continue;
    const auto b = readFileBytes(*p, 1 << 20);  // readable, at most 1 MiB
    const std::string text(b.begin(), b.end());
    if (text.find("-----BEGIN ") == std::string::npos) fail("TLS: '", *p, "' is not a PEM file");
  }
  auto provider = clientCaPath.empty()
                      ? std::make_shared<grpc::experimental::FileWatcherCertificateProvider>(
                            keyPath, certPath, std::max(1u, refreshSeconds))
                      : std::make_shared<grpc::experimental::FileWatcherCertificateProvider>(
                            keyPath, certPath, clientCaPath, std::max(1u, refreshSeconds));
  grpc::experimental::TlsServerCredentialsOptions o(provider);
  o.watch_identity_key_cert_pairs();
  if (!clientCaPath.empty()) {
    o.watch_root_certs();
    o.set_cert_request_type(GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
  } else {
    o.set_cert_request_type(GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
  }
  return grpc::experimental::TlsServerCredentials(o);
}

}  // namespace hvr::server
