#include "server/registry.h"

#include <filesystem>
#include <mutex>

#include "core/base/error.h"

namespace hvr::server {

AvatarRegistry::Report AvatarRegistry::reload(const std::string& dir) {
  Report rep;
  std::map<std::string, std::shared_ptr<const Avatar>> next;
  {
    std::shared_lock lock(mu_);
    next = avatars_;
  }
  std::map<std::string, bool> seen;
  std::map<std::string, std::pair<uintmax_t, int64_t>> newStamps;
  std::error_code ec;
  if (!dir.empty() && std::filesystem::is_directory(dir, ec)) {
    for (auto& e : std::filesystem::directory_iterator(dir, ec)) {
      const std::string file = e.path().filename().string();
      const std::string name = avatarNameFromPath(file);
      if (name.empty()) continue;
      seen[name] = true;
      // Unchanged files (same size and modification time) keep their loaded avatar: a reload storm
      // costs a stat per file, not a parse and a new copy of every network.
      std::error_code se;
      const auto stamp =
          std::make_pair(std::filesystem::file_size(e.path(), se),
                         std::filesystem::last_write_time(e.path(), se).time_since_epoch().count());
      {
        std::shared_lock lock(mu_);
        auto st = stamps_.find(name);
        if (!se && st != stamps_.end() && st->second == stamp && next.count(name)) {
          rep.unchanged.push_back(name);
          continue;
        }
      }
      try {
        auto a = std::make_shared<Avatar>(Avatar::load(e.path().string()));
        a->cfg.name = name;
        next[name] = a;
        rep.loaded.push_back(name);
        if (!se) newStamps[name] = stamp;
        if (!a->source.digestVerified) rep.unverified.push_back(file);
      } catch (const std::exception& ex) {
        rep.refused.push_back(file + ": " +
                              ex.what());  // the previous avatar of that name keeps serving
      }
    }
  }
  std::unique_lock lock(mu_);
  for (auto& n : fromDir_)
    if (!seen.count(n)) next.erase(n);  // the file was removed
  fromDir_.clear();
  for (auto& [n, v] : seen) fromDir_.insert(n);
  for (auto& [n, st] : newStamps) stamps_[n] = st;
  for (auto it = stamps_.begin(); it != stamps_.end();)
    it = seen.count(it->first) ? std::next(it) : stamps_.erase(it);
  avatars_.swap(next);
  return rep;
}

void AvatarRegistry::add(const std::string& name, std::shared_ptr<const Avatar> a) {
  std::unique_lock lock(mu_);
  avatars_[name] = std::move(a);
}

std::shared_ptr<const Avatar> AvatarRegistry::get(const std::string& name) const {
  std::shared_lock lock(mu_);
  auto it = avatars_.find(name);
  return it == avatars_.end() ? nullptr : it->second;
}

std::vector<std::string> AvatarRegistry::names() const {
  std::shared_lock lock(mu_);
  std::vector<std::string> n;
  for (auto& [k, v] : avatars_) n.push_back(k);
  return n;
}

}  // namespace hvr::server
