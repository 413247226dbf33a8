// hvr-server's stored appearances (CreateAppearance and the appearance_id of a render): bounded
// (server-wide and per tenant), unguessable ids (128 random bits), owner-scoped when authentication
// is on (another tenant's id is PERMISSION_DENIED). Thread-safe.
#pragma once
#include <grpcpp/grpcpp.h>

#include <map>
#include <mutex>
#include <string>

#include "hvr/v1/hvr.pb.h"
#include "server/auth.h"

namespace hvr::server {

class AppearanceStore {
 public:
  explicit AppearanceStore(int maxAppearances) : max_(maxAppearances) {}
  // Stores `edit` (already validated) for `avatar` as the tenant's: RESOURCE_EXHAUSTED when the
  // server or the tenant is at its maximum.
  grpc::Status create(const std::string& avatar, const hvr::v1::Edit& edit, const Tenant& t,
                      hvr::v1::Appearance* out);
  // NOT_FOUND, or PERMISSION_DENIED when another tenant owns it.
  grpc::Status get(const std::string& id, const Tenant& t, hvr::v1::Appearance* out) const;
  // The tenant's appearances (of `avatar` when not empty).
  void list(const Tenant& t, const std::string& avatar, hvr::v1::ListAppearancesResponse* r) const;
  grpc::Status remove(const std::string& id, const Tenant& t);

 private:
  struct Stored {
    hvr::v1::Appearance a;
    std::string owner;  // tenant name ("" when authentication is off)
  };
  grpc::Status find(const std::string& id, const Tenant& t, const Stored** out) const;
  const int max_;
  mutable std::mutex mu_;
  std::map<std::string, Stored> apps_;
};

}  // namespace hvr::server
