#include "core/base/default_assets.h"

#include <cstdlib>
#include <filesystem>

namespace hvr {

std::string assetsDir() {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (const char* env = std::getenv("HVR_ASSETS_DIR"); env && *env) return env;
  for (const char* dir : {HVR_SOURCE_ASSETS_DIR, "/usr/share/hvr/assets"})
    if (fs::is_directory(fs::path(dir) / "avatars", ec)) return dir;
  return HVR_SOURCE_ASSETS_DIR;
}

std::string defaultAsset(const std::string& rel) { return assetsDir() + "/" + rel; }

}  // namespace hvr
