#include "server/appearance_store.h"

#include <cstdio>
#include <random>

#include "proto/edit.h"

namespace hvr::server {

using grpc::Status;
using grpc::StatusCode;
namespace pb = hvr::v1;

namespace {
std::string randomId() {
  static std::mutex mu;
  static std::random_device rd;
  std::lock_guard<std::mutex> lock(mu);
  char buf[40];
  std::snprintf(buf, sizeof buf, "app-%08x%08x%08x%08x", rd(), rd(), rd(), rd());
  return buf;
}
}  // namespace

Status AppearanceStore::find(const std::string& id, const Tenant& t, const Stored** out) const {
  auto it = apps_.find(id);
  if (it == apps_.end())
    return Status(StatusCode::NOT_FOUND, "appearance " + api::echo(id) + " not found");
  if (it->second.owner != t.name)
    return Status(StatusCode::PERMISSION_DENIED,
                  "appearance " + api::echo(id) + " belongs to another tenant");
  *out = &it->second;
  return Status::OK;
}

Status AppearanceStore::create(const std::string& avatar, const pb::Edit& edit, const Tenant& t,
                               pb::Appearance* a) {
  std::lock_guard<std::mutex> lock(mu_);
  if (int(apps_.size()) >= max_)
    return Status(StatusCode::RESOURCE_EXHAUSTED,
                  "the server stores " + std::to_string(apps_.size()) +
                      " appearances, its max appearances; delete some (DeleteAppearance) first");
  if (t.maxAppearances > 0) {
    int own = 0;
    for (auto& [id, x] : apps_) own += x.owner == t.name;
    if (own >= t.maxAppearances)
      return Status(StatusCode::RESOURCE_EXHAUSTED,
                    "tenant " + api::echo(t.name) + " stores " + std::to_string(own) +
                        " appearances, its max_appearances; delete some first");
  }
  std::string id = randomId();  // unguessable: 128 random bits
  while (apps_.count(id)) id = randomId();
  a->set_id(id);
  a->set_avatar(avatar);
  *a->mutable_edit() = edit;
  apps_[id] = Stored{*a, t.name};
  return Status::OK;
}

Status AppearanceStore::get(const std::string& id, const Tenant& t, pb::Appearance* out) const {
  std::lock_guard<std::mutex> lock(mu_);
  const Stored* s = nullptr;
  if (Status e = find(id, t, &s); !e.ok()) return e;
  *out = s->a;
  return Status::OK;
}

void AppearanceStore::list(const Tenant& t, const std::string& avatar,
                           pb::ListAppearancesResponse* r) const {
  std::lock_guard<std::mutex> lock(mu_);
  for (auto& [id, x] : apps_)
    if (x.owner == t.name && (avatar.empty() || x.a.avatar() == avatar))
      *r->add_appearances() = x.a;
}

Status AppearanceStore::remove(const std::string& id, const Tenant& t) {
  std::lock_guard<std::mutex> lock(mu_);
  const Stored* s = nullptr;
  if (Status e = find(id, t, &s); !e.ok()) return e;
  apps_.erase(id);
  return Status::OK;
}

}  // namespace hvr::server
