// The avatars hvr-server serves: every *.avatar.safetensors of a folder, named by its file (the
// name rule of core/avatar: avatarNameFromPath). A reload keeps the loaded avatar when its new file
// is broken, and skips files whose size and modification time did not change.
#pragma once
#include <cstdint>
#include <map>
#include <memory>
#include <set>
#include <shared_mutex>
#include <string>
#include <vector>

#include "core/avatar/avatar.h"

namespace hvr::server {

class AvatarRegistry {
 public:
  struct Report {
    std::vector<std::string> loaded, refused;  // refused: "file: reason"
    std::vector<std::string> unverified;       // loaded without an integrity digest to check
    std::vector<std::string> unchanged;  // same size and modification time: the loaded avatar stays
  };
  // (Re)loads every *.avatar.safetensors of `dir`; a file that fails to load keeps the avatar it
  // would replace. Avatars whose file disappeared are dropped.
  Report reload(const std::string& dir);
  void add(const std::string& name, std::shared_ptr<const Avatar> a);
  std::shared_ptr<const Avatar> get(const std::string& name) const;
  std::vector<std::string> names() const;

 private:
  mutable std::shared_mutex mu_;
  std::map<std::string, std::shared_ptr<const Avatar>> avatars_;
  std::set<std::string> fromDir_;
  // File size and modification time of each loaded file.
  std::map<std::string, std::pair<uintmax_t, int64_t>> stamps_;
};

}  // namespace hvr::server
